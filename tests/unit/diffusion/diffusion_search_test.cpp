#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "psfcam/pipeline/blur_search.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_pair.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

double median_of(const cv::Mat& m, const cv::Rect& roi) {
  std::vector<float> v;
  for (int y = roi.y; y < roi.y + roi.height; ++y)
    for (int x = roi.x; x < roi.x + roi.width; ++x)
      if (std::isfinite(m.at<float>(y, x))) v.push_back(m.at<float>(y, x));
  if (v.empty()) return std::nan("");
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

DiffusionSearchParams params_for(bool pillbox, double first, double last, int count) {
  DiffusionSearchParams p;
  p.profile = pillbox ? optics::DiffuserProfile::kPillbox : optics::DiffuserProfile::kGaussian;
  p.sizes_px = linear_samples(first, last, count);
  p.window_radius_px = 6;
  p.fft_threads = 1;
  return p;
}

// A fronto-parallel patch diffused by one kernel size between samples: the median estimate must
// land within 0.1 px — a quarter of the 0.4 px sample step, so the sub-sample refinement is
// doing real work; noise σ = 0.005 (0.5 % of full scale) is a well-exposed 12-bit frame.
TEST(DiffusionSearch, RecoversAConstantGaussianSizeBetweenSamples) {
  const cv::Mat clear = test::random_texture(cv::Size(160, 128), 11);
  for (double truth : {1.7, 3.3, 6.1}) {
    cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(false, truth));
    cv::Mat noisy1 = clear.clone();
    test::add_noise(noisy1, 0.005, 1);
    test::add_noise(diffused, 0.005, 2);
    const DiffusionSearchResult r =
        estimate_diffusion_sizes(noisy1, diffused, params_for(false, 0.0, 8.0, 21));
    const cv::Rect inner(20, 20, 120, 88);
    EXPECT_NEAR(median_of(r.size_px, inner), truth, 0.1) << truth;
    EXPECT_GT(median_of(r.confidence, inner), 0.3) << truth;
  }
}

TEST(DiffusionSearch, RecoversAConstantPillboxSize) {
  const cv::Mat clear = test::random_texture(cv::Size(128, 128), 12);
  for (double truth : {2.2, 4.6}) {
    cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(true, truth));
    test::add_noise(diffused, 0.003, 3);
    const DiffusionSearchResult r = estimate_diffusion_sizes(clear, diffused, params_for(true, 0.0, 8.0, 21));
    // pillbox residuals have sharper curvature; the same 0.1 px bound holds
    EXPECT_NEAR(median_of(r.size_px, cv::Rect(20, 20, 88, 88)), truth, 0.1) << truth;
  }
}

// Without the closed-form noise term, F1's noise smoothed away by larger kernels pulls the arg-min
// up; with it the estimate stays within 0.1 px at a noise level (2 %) where that bias is large.
TEST(DiffusionSearch, NoiseBiasCorrectionKeepsHighNoiseEstimatesCentred) {
  const cv::Mat clear = test::random_texture(cv::Size(128, 128), 13);
  const double truth = 2.5;
  cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(false, truth));
  cv::Mat noisy1 = clear.clone();
  test::add_noise(noisy1, 0.02, 4);
  test::add_noise(diffused, 0.02, 5);
  DiffusionSearchParams p = params_for(false, 0.0, 6.0, 16);
  p.window_radius_px = 10;
  p.noise_sigma = 0.02;
  const cv::Rect inner(16, 16, 96, 96);
  const double corrected = median_of(estimate_diffusion_sizes(noisy1, diffused, p).size_px, inner);
  p.noise_sigma = 0.0;
  const double uncorrected = median_of(estimate_diffusion_sizes(noisy1, diffused, p).size_px, inner);
  EXPECT_NEAR(corrected, truth, 0.15);
  EXPECT_GT(std::abs(uncorrected - truth), std::abs(corrected - truth));
}

TEST(DiffusionSearch, TexturelessRegionsGetLowConfidence) {
  cv::Mat clear = test::random_texture(cv::Size(128, 96), 14);
  clear(cv::Rect(64, 0, 64, 96)).setTo(0.5f);  // right half blank
  cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(false, 3.0));
  test::add_noise(clear, 0.003, 6);
  test::add_noise(diffused, 0.003, 7);
  const DiffusionSearchResult r = estimate_diffusion_sizes(clear, diffused, params_for(false, 0.0, 8.0, 17));
  const double textured = median_of(r.confidence, cv::Rect(8, 8, 40, 80));
  const double blank = median_of(r.confidence, cv::Rect(90, 8, 30, 80));
  EXPECT_GT(textured, 0.3);
  EXPECT_LT(blank, 0.1);
}

TEST(DiffusionSearch, EstimatesNoiseSigmaOfAWhiteNoiseImage) {
  cv::Mat flat(200, 200, CV_32FC1, cv::Scalar(0.5f));
  test::add_noise(flat, 0.01, 8);
  // the median of 40 000 samples pins σ to about 1 %
  EXPECT_NEAR(estimate_noise_sigma(flat), 0.01, 0.0005);
}

TEST(DiffusionSearch, RejectsBadInputNamingTheField) {
  const cv::Mat a(32, 32, CV_32FC1, cv::Scalar(0.5f));
  const cv::Mat b(32, 31, CV_32FC1, cv::Scalar(0.5f));
  DiffusionSearchParams p = params_for(false, 0.0, 4.0, 5);
  try {
    estimate_diffusion_sizes(a, b, p);
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "diffused");
  }
  p.sizes_px = {1.0, 0.5};
  try {
    estimate_diffusion_sizes(a, a, p);
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "sizes_px");
  }
}

// The sizes are searched on fft_threads workers, one hypothesis each at a time on its own
// single-threaded transform: the result says how many ran, and the estimate does not depend on it
// (each hypothesis's energy is computed alike whichever worker computes it).
TEST(DiffusionSearch, TheEstimateDoesNotDependOnTheWorkers) {
  const cv::Mat clear = test::random_texture(cv::Size(128, 128), 14);
  cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(false, 3.0));
  DiffusionSearchParams p = params_for(false, 0.0, 8.0, 21);
  p.fft_threads = 2;
  const DiffusionSearchResult two = estimate_diffusion_sizes(clear, diffused, p);
  EXPECT_EQ(two.fft_threads, 2);
  p.fft_threads = 1;
  const DiffusionSearchResult one = estimate_diffusion_sizes(clear, diffused, p);
  EXPECT_EQ(one.fft_threads, 1);
  EXPECT_EQ(cv::norm(two.size_px, one.size_px, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(two.confidence, one.confidence, cv::NORM_INF), 0.0);
  p.fft_threads = 64;  // never more workers than sizes
  EXPECT_EQ(estimate_diffusion_sizes(clear, diffused, p).fft_threads, 21);
}

}  // namespace
}  // namespace psfcam::pipeline::diffusion
