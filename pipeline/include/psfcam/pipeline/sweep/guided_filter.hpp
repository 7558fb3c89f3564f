#pragma once
// The guided filter (He, Sun and Tang) with a grey guide, for many inputs filtered against one
// guide: the sweep's level-0 cost slices, one per frame, all guided by the in-focus image. The
// guide's box means and variance are formed once; each input then costs two passes of two box
// means each (box_means: mean(p) and mean(I·p), giving a and b row by row; then mean(a) and
// mean(b), giving q), into buffers the filter keeps between calls (no allocation per slice).
//
//   a = cov(I, p) / (var(I) + eps),  b = mean(p) − a·mean(I),  q = mean(a)·I + mean(b)
//
// with every mean over the (2·radius+1)² box, borders reflected (as cv::ximgproc's guided filter;
// its output agrees to float rounding, ≤ 2e-5, tests/unit/pipeline_sweep/guided_filter_test.cpp).

#include <opencv2/core.hpp>

namespace psfcam::pipeline::sweep {

class GreyGuidedFilter {
 public:
  // `guide`: CV_32FC1, of the inputs' size (a row range of a larger image is read as a view:
  // its box means use the real rows beyond it). radius ≥ 1, eps > 0.
  GreyGuidedFilter(const cv::Mat& guide, int radius, double eps);
  // q for `input` (CV_32FC1, the guide's size) into `out` (may be `input`).
  void filter(const cv::Mat& input, cv::Mat& out);

 private:
  cv::Mat guide_, mean_guide_, inv_var_;
  cv::Mat a_, b_;
  cv::Size box_;
};

}  // namespace psfcam::pipeline::sweep
