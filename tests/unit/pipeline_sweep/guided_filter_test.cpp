#include "psfcam/pipeline/sweep/guided_filter.hpp"

#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>
#include <opencv2/ximgproc/edge_filter.hpp>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {
namespace {

cv::Mat random_image(cv::Size size, unsigned seed, double blur) {
  cv::Mat m(size, CV_32F);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0.0, 1.0);
  if (blur > 0) cv::GaussianBlur(m, m, cv::Size(), blur);
  return m;
}

double max_abs_diff(const cv::Mat& a, const cv::Mat& b) {
  cv::Mat d;
  cv::absdiff(a, b, d);
  double mx = 0;
  cv::minMaxLoc(d, nullptr, &mx);
  return mx;
}

// The oracle: OpenCV's own guided filter (ximgproc) on the same guide and input, borders included.
// Both are float box means of the same quantities; they differ by rounding, at most 2e-5 here (at
// radius 1 and eps 1e-4, where a = cov/(var + eps) amplifies it) on values in 0..1. Another border
// rule or a wrong mean would differ by 1e-2 or more.
TEST(GreyGuidedFilter, AgreesWithOpenCvsGuidedFilter) {
  const cv::Mat guide = random_image({211, 163}, 1, 1.5), input = random_image({211, 163}, 2, 0.0);
  for (int radius : {1, 4, 8}) {
    for (double eps : {1e-4, 1e-2}) {
      cv::Mat ours, theirs;
      GreyGuidedFilter(guide, radius, eps).filter(input, ours);
      cv::ximgproc::createGuidedFilter(guide, radius, eps)->filter(input, theirs);
      EXPECT_LT(max_abs_diff(ours, theirs), 1e-4) << "radius " << radius << " eps " << eps;
    }
  }
}

// Where the input is a linear function of the guide in every window, a = the slope and b = the
// offset exactly (as eps → 0), so the output is the input.
TEST(GreyGuidedFilter, KeepsAnInputLinearInTheGuide) {
  const cv::Mat guide = random_image({120, 90}, 3, 2.0);
  cv::Mat input = 2.0 * guide + 0.25, out;
  GreyGuidedFilter(guide, 5, 1e-9).filter(input, out);
  EXPECT_LT(max_abs_diff(out, input), 2e-3);
}

// One filter, many inputs, output in place: each call gives what a fresh filter gives.
TEST(GreyGuidedFilter, ReusedAndInPlaceGiveTheFreshResult) {
  const cv::Mat guide = random_image({64, 80}, 4, 1.0);
  GreyGuidedFilter reused(guide, 3, 1e-3);
  for (unsigned seed = 10; seed < 13; ++seed) {
    cv::Mat input = random_image({64, 80}, seed, 0.0), fresh;
    GreyGuidedFilter(guide, 3, 1e-3).filter(input, fresh);
    reused.filter(input, input);
    EXPECT_EQ(max_abs_diff(input, fresh), 0.0);
  }
}

TEST(GreyGuidedFilter, RefusesBadArguments) {
  const cv::Mat guide = random_image({16, 16}, 5, 0.0);
  EXPECT_THROW(GreyGuidedFilter(guide, 0, 1e-3), PipelineError);
  EXPECT_THROW(GreyGuidedFilter(guide, 2, 0.0), PipelineError);
  cv::Mat wrong(8, 8, CV_32F, cv::Scalar(0)), out;
  GreyGuidedFilter f(guide, 2, 1e-3);
  EXPECT_THROW(f.filter(wrong, out), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
