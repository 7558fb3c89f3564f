#include "psfcam/pipeline/coded/spectral.hpp"

#include <gtest/gtest.h>

#include <cmath>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/pair_dfd.hpp"

using namespace psfcam::pipeline::coded;
namespace optics = psfcam::optics;

namespace {

double max_abs_difference(const cv::Mat& a, const cv::Mat& b) { return cv::norm(a, b, cv::NORM_INF); }

}  // namespace

TEST(DirectOtf, EqualsTheFftOfTheZeroPaddedKernel) {
  // An asymmetric coded kernel (both orientations) on an odd × even grid.
  const cv::Mat pattern = optics::levin2007_transmittance();
  RealFft2 fft(45, 64);
  const DirectOtf direct(45, 64);
  for (double blur : {-9.3, 0.4, 6.0, 13.7}) {
    const cv::Mat psf = pattern_psf(pattern, blur);
    EXPECT_LT(max_abs_difference(direct.otf(psf), psf_to_otf(psf, fft)), 2e-6) << "blur " << blur;
  }
}

TEST(DirectOtf, WrapsKernelsLargerThanTheGrid) {
  const cv::Mat psf = pattern_psf(optics::levin2007_transmittance(), 21.0);  // 23×23 on 16×20
  RealFft2 fft(16, 20);
  EXPECT_LT(max_abs_difference(DirectOtf(16, 20).otf(psf), psf_to_otf(psf, fft)), 2e-6);
}

TEST(RealFft2, UnnormalisedTransformsMatchTheNormalisedOnesAndMeasuredPlans) {
  cv::Mat image(36, 50, CV_32FC1);
  cv::RNG(1).fill(image, cv::RNG::UNIFORM, 0.0, 1.0);
  RealFft2 estimate(36, 50);
  RealFft2 measured(36, 50, 1, FftPlanning::kMeasure);
  cv::Mat reference, spectrum(36, 26, CV_32FC2), back(36, 50, CV_32FC1);
  estimate.forward(image, reference);
  measured.forward_unnormalised(image, spectrum);
  const double n = 36.0 * 50.0;
  EXPECT_LT(max_abs_difference(spectrum / std::sqrt(n), reference), 1e-5);
  measured.inverse_unnormalised(spectrum, back);
  EXPECT_LT(max_abs_difference(back / n, image), 1e-5);
}

TEST(CubicFit, MatchesCubicMinimumForEveryWindow) {
  const double x[5] = {1.0, 1.5, 2.0, 3.0, 4.0};  // uneven, as after a fine pass
  const double w[5] = {3.0, 1.2, 0.7, 1.1, 2.9};
  const CubicFit fit(x, 5);
  EXPECT_DOUBLE_EQ(fit.minimum(w, 1.5, 3.0), cubic_minimum(x, w, 5, 1.5, 3.0));
  const CubicFit few(x, 3);
  EXPECT_DOUBLE_EQ(few.minimum(w, 1.0, 2.0), 2.0);  // fewer than 4 samples: the best one
}

namespace psfcam::pipeline::coded {
namespace {

// An estimated plan takes a second thread only with kMinFftPixelsPerThread pixels for each; a
// measured one keeps what it is given (FFTW's measurement tries fewer itself).
TEST(RealFft2, EstimatedPlansGetThreadsBySize) {
  EXPECT_EQ(RealFft2(128, 128, 2).threads(), 1);
  EXPECT_EQ(RealFft2(1100, 1100, 2).threads(), 2);
  EXPECT_EQ(RealFft2(1100, 1100, 1).threads(), 1);
  EXPECT_EQ(RealFft2(128, 128, 2, FftPlanning::kMeasure).threads(), 2);
}

}  // namespace
}  // namespace psfcam::pipeline::coded
