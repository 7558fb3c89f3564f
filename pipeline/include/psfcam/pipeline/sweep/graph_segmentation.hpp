#pragma once
// Felzenszwalb–Huttenlocher graph segmentation ("Efficient Graph-Based Image Segmentation", IJCV
// 2004), as OpenCV's cv::ximgproc::segmentation::GraphSegmentation computes it, without linking
// ximgproc (pipeline README: it and imgcodecs cost every process ~0.1–0.2 s and ~49 MB at start).
//
// - The image (any depth, 1–4 channels) is converted to float and smoothed by a Gaussian of
//   `sigma` px (cv::GaussianBlur, kernel from sigma, borders reflected; sigma ≤ 0 is taken as 0.001).
// - Graph: every pixel joined to its 4 neighbours; weight = Euclidean distance of the smoothed
//   colours (float). ximgproc lists each pair from both ends; the second listing can never merge
//   (graph_segmentation.cpp), so each pair is listed once, in ximgproc's order of first listings.
// - Edges in increasing weight, equal weights in the order listed (a stable radix sort; ximgproc
//   uses std::sort, which leaves equal weights in an order of its own). Components C1, C2 joined
//   by an edge of weight w merge when w ≤ Int(C1) + k/|C1| and w ≤ Int(C2) + k/|C2| (Int: the
//   weight of the edge that last grew the component; a single pixel's threshold is k).
// - Then, in the same edge order, every edge that did not merge joins its two components when
//   either has fewer than `min_size` pixels.
// - Labels CV_32S 0..count-1, numbered in raster order of first appearance (as ximgproc numbers
//   them). Identical labels to ximgproc's on textured and flat images; where distinct edges'
//   weights tie (8-bit steps), the small-segment pass may join a few small segments differently
//   (tests/unit/pipeline_sweep/graph_segmentation_test.cpp).

#include <opencv2/core.hpp>

namespace psfcam::pipeline::sweep {

// Returns the labels; `count` (optional) receives the number of segments.
cv::Mat graph_segmentation(const cv::Mat& image, double sigma, float k, int min_size, int* count = nullptr);

// The same in two steps: the float conversion and the Gaussian (OpenCV, on the cores), then the
// graph on the smoothed image, which calls nothing of OpenCV's that runs in parallel: it can run
// on a thread beside other work (OpenCV's parallel_for_ serves one caller at a time; any other
// runs serially) without taking the cores from that work.
cv::Mat graph_segmentation_smoothing(const cv::Mat& image, double sigma);
cv::Mat graph_segmentation_of_smoothed(const cv::Mat& smooth, float k, int min_size, int* count = nullptr);

}  // namespace psfcam::pipeline::sweep
