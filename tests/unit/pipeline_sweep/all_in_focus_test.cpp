#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_stack.hpp"

#include <gtest/gtest.h>
#include <opencv2/imgproc.hpp>

namespace psfcam::pipeline::sweep {
namespace {
using namespace testing;

TEST(AllInFocus, WeightIsVarianceOfLaplacianOverPatch) {
  const cv::Mat img = one_over_f_texture({40, 32}, 3);
  const int d = 7;
  const cv::Mat w = focus_weight(img, d);
  cv::Mat lap;
  cv::Laplacian(img, lap, CV_32F, 1, 1.0, 0.0, cv::BORDER_REFLECT);
  // Brute-force variance at interior pixels (eq 6.14); float sums over 49 values agree to ~1e-6
  // relative, so 1e-4 relative leaves room for the box filter's running sums.
  for (const cv::Point p : {cv::Point(10, 10), cv::Point(20, 15), cv::Point(33, 25)}) {
    const cv::Mat patch = lap(cv::Rect(p.x - d / 2, p.y - d / 2, d, d));
    cv::Scalar mean, stddev;
    cv::meanStdDev(patch, mean, stddev);
    const double var = stddev[0] * stddev[0];
    EXPECT_NEAR(w.at<float>(p), var, 1e-4 * var + 1e-9);
  }
}

TEST(AllInFocus, SharperThanMeanOfStackAndCloseToTexture) {
  const cv::Size size(128, 96);
  const cv::Mat sharp = one_over_f_texture(size, 11);
  const auto stack = render_stack(sharp, staircase_index(size, 4, 3.0f, 15.0f), 20, 0.7, 0.002, 5);
  const auto r = all_in_focus(stack.frames, AllInFocusParams{});
  cv::Mat mean(size, CV_32F, cv::Scalar(0));
  for (const auto& f : stack.frames) mean += f / 20.0;
  const double psnr = psnr_db(r.image, sharp, 4);
  const double psnr_mean = psnr_db(mean, sharp, 4);
  RecordProperty("psnr_db", std::to_string(psnr));
  std::printf("all-in-focus PSNR %.2f dB, mean image %.2f dB\n", psnr, psnr_mean);
  // The weighted mean must beat the plain mean by a wide margin (fig. 6.7 a vs c) and be near the
  // sharp texture: noise σ = 0.002 alone limits PSNR to 54 dB; the neighbours of the in-focus
  // frame (blur 0.7 px) carry comparable weight, which costs detail at the finest scale.
  EXPECT_GT(psnr, psnr_mean + 8.0);
  EXPECT_GT(psnr, 33.0);
}

TEST(AllInFocus, FlatRegionFallsBackToMean) {
  std::vector<cv::Mat> frames = {cv::Mat(16, 16, CV_32F, cv::Scalar(0.25)), cv::Mat(16, 16, CV_32F, cv::Scalar(0.75))};
  const auto r = all_in_focus(frames, AllInFocusParams{});
  EXPECT_NEAR(r.image.at<float>(8, 8), 0.5f, 1e-5f);
}

TEST(AllInFocus, RejectsEvenPatch) {
  std::vector<cv::Mat> frames = {cv::Mat(16, 16, CV_32F, cv::Scalar(0))};
  EXPECT_THROW(all_in_focus(frames, AllInFocusParams{6, 1e-10}), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
