#include "psfcam/pipeline/sweep/all_in_focus.hpp"

#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_stack.hpp"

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
  std::vector<cv::Mat> frames = {cv::Mat(16, 16, CV_32F, cv::Scalar(0.25)),
                                 cv::Mat(16, 16, CV_32F, cv::Scalar(0.75))};
  const auto r = all_in_focus(frames, AllInFocusParams{});
  EXPECT_NEAR(r.image.at<float>(8, 8), 0.5f, 1e-5f);
}

TEST(AllInFocus, RejectsEvenPatch) {
  std::vector<cv::Mat> frames = {cv::Mat(16, 16, CV_32F, cv::Scalar(0))};
  EXPECT_THROW(all_in_focus(frames, AllInFocusParams{6, 1e-10}), PipelineError);
}

// Immerkær's estimate on a ramp (planar signal, which the mask cancels) with known noise, and the
// noise-to-texture ratio that switches the weights' prefilter: low for a clean textured stack,
// near 1 when the texture's Laplacian is below the noise's.
TEST(AllInFocus, NoiseEstimateAndNoiseToTextureRatio) {
  const cv::Size size(200, 150);
  cv::Mat ramp(size, CV_32F);
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x) ramp.at<float>(y, x) = 0.2f + 0.002f * x + 0.001f * y;
  cv::RNG rng(5);
  cv::Mat noise(size, CV_32F);
  rng.fill(noise, cv::RNG::NORMAL, 0.0, 0.01);
  EXPECT_NEAR(noise_sigma(ramp + noise), 0.01, 0.0005);  // 5 %: the estimator's spread at 30 000 px
  EXPECT_LT(noise_sigma(ramp), 1e-5);

  const cv::Mat texture = one_over_f_texture(size, 8);
  std::vector<cv::Mat> clean, buried;
  for (int i = 0; i < 5; ++i) {
    cv::Mat n(size, CV_32F);
    rng.fill(n, cv::RNG::NORMAL, 0.0, 0.002);
    clean.push_back(blur_by(texture, 1.5 * std::abs(i - 2)) + n);
    rng.fill(n, cv::RNG::NORMAL, 0.0, 0.05);
    buried.push_back(0.5f + 0.02f * (blur_by(texture, 1.5 * std::abs(i - 2)) - 0.5f) + n);
  }
  double sigma = 0.0;
  EXPECT_LT(noise_to_texture(clean, &sigma), 0.03);
  EXPECT_NEAR(sigma, 0.002, 0.0005);
  EXPECT_GT(noise_to_texture(buried), 0.5);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
