#pragma once
// Normalised box means of float images, fused with what the pipeline does with them.
//
// OpenCV's box filter for CV_32F sums each row in double with one running sum, then each column
// with another. These functions give the same values bit for bit: the same double sums, added in
// the same order, scaled and rounded to float the same way. They run four rows' sums side by side
// and the column sums two lanes at a time, over tiles of 128 columns whose running sums stay in
// the first-level cache, so they take about two thirds of OpenCV's time where the image is in
// cache. On two cores at once a frame-sized box filter is bound by memory instead; there the gain
// is in box_means(): several means of the same pixels in one pass, handed to the caller row by
// row, so a stage reads its planes once and never writes the means out.
//
// Borders are BORDER_REFLECT, the window is k×k and centred. A value or a square of a submatrix
// reads the parent's pixels beyond its edges and reflects at the parent's edges, as OpenCV's
// filters do without BORDER_ISOLATED; a product, a difference or a sum of magnitudes reflects at its own
// edges, as a box filter of the product image would. Windows below 7 and other types go to OpenCV itself.

#include <functional>
#include <initializer_list>
#include <opencv2/core.hpp>

namespace psfcam::pipeline {

// The mean of src over the k×k window at each pixel (cv::boxFilter, normalised).
void box_mean(const cv::Mat& src, cv::Mat& dst, int k);

// The mean of src² over the k×k window at each pixel (cv::sqrBoxFilter, normalised).
void box_mean_of_squares(const cv::Mat& src, cv::Mat& dst, int k);

// One quantity to average: a plane's values, their squares, the float product a·b, |a − b| or
// |a| + |b| (as cv::multiply, cv::absdiff and cv::add of cv::abs round them).
struct BoxTerm {
  enum class Kind { value, square, product, abs_difference, abs_sum };
  Kind kind = Kind::value;
  const cv::Mat* a = nullptr;
  const cv::Mat* b = nullptr;  // product, abs_difference and abs_sum only
};

// Called for each output row segment: row y, columns [x0, x1), means[t][x − x0] the k×k mean of
// term t at (x, y). Segments come top to bottom within a tile of columns; each pixel once.
using BoxEmit = std::function<void(int y, int x0, int x1, const float* const* means)>;

// The k×k means of up to four terms of CV_32FC1 planes of one size, each equal bit for bit to
// cv::boxFilter of that term's plane. Throws cv::Exception on other types, sizes or windows.
void box_means(std::initializer_list<BoxTerm> terms, int k, const BoxEmit& emit);

}  // namespace psfcam::pipeline
