#pragma once
// Stage 4: over-segment the all-in-focus image and fill the holes of the reliable index map inside
// each segment (thesis §6.5.3): a plane fitted to the segment's reliable indices where it has at
// least m of them, otherwise the nearest reliable index — never an average across a depth edge.

#include <future>
#include <opencv2/core.hpp>
#include <string>

#include "psfcam/pipeline/sweep/stage_report.hpp"

namespace psfcam::pipeline::sweep {

struct SegmentationParams {
  // Felzenszwalb–Huttenlocher graph segmentation (graph_segmentation.hpp, as OpenCV ximgproc's).
  double sigma = 0.5;  // pre-smoothing, px of the segmented image
  // Merge threshold in 8-bit grey-level units (larger = bigger segments). 50 over-segments a
  // textured 1/f scene into segments of a few hundred pixels, small enough to follow depth edges.
  double k = 50.0;
  int min_size_px = 50;  // smallest segment, full-resolution px
  int downscale = 2;     // segment an image reduced by this factor, labels scaled back (1, 2 or 4)
};

struct Segmentation {
  cv::Mat labels;  // CV_32S, 0..count-1, full size
  int count = 0;
  StageReport report;
};

Segmentation oversegment(const cv::Mat& all_in_focus, const SegmentationParams& params);

// The over-segmentation started now and collected later, so that its graph (serial, about 60 ms
// of one core at 1280×1024) runs beside other work: the constructor checks the parameters and
// reduces and smooths the image on the calling thread (OpenCV, on the cores); with `beside`, the
// graph then runs on a thread of its own, which calls nothing of OpenCV's that runs in parallel
// (graph_segmentation_of_smoothed), so the caller's own parallel work keeps both cores. get()
// waits for the graph and scales the labels back (on the calling thread): the labels equal
// oversegment()'s. Without `beside` the graph runs in get(). Destroying an uncollected one waits
// for its graph.
class OversegmentLater {
 public:
  OversegmentLater(const cv::Mat& all_in_focus, const SegmentationParams& params, bool beside);
  OversegmentLater(const OversegmentLater&) = delete;
  OversegmentLater& operator=(const OversegmentLater&) = delete;
  ~OversegmentLater();
  Segmentation get();

 private:
  struct Graph {
    cv::Mat labels;
    int count = 0;
    double ms = 0.0;
  };
  SegmentationParams params_;
  cv::Size size_;
  bool beside_ = false;
  double caller_ms_ = 0.0;  // the calling thread's share so far
  std::future<Graph> graph_;
};

enum FillKind : unsigned char { kFillReliable = 0, kFillPlane = 1, kFillNearest = 2 };

struct FillResult {
  cv::Mat index;      // CV_32F, every pixel set (unless no pixel was reliable: then NaN)
  cv::Mat fill_kind;  // CV_8U FillKind per pixel
  StageReport report;
};

// `reliable`: CV_32F with NaN holes; `labels` from oversegment(). Plane values are clamped to the
// range of the segment's own reliable indices, so a plane never extrapolates beyond what was seen.
FillResult fill_index_holes(const cv::Mat& reliable, const Segmentation& segmentation, int m);

}  // namespace psfcam::pipeline::sweep
