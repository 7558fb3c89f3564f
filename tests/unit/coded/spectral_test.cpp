#include "psfcam/pipeline/coded/spectral.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <vector>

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

TEST(DirectOtf, ARowPairIsTheRowAndItsMirror) {
  // Rows u and rows − u of the FFT's OTF, on an even and an odd grid, including the self-mirrored
  // rows 0 and rows/2 (whose first output is the row).
  const cv::Mat psf = pattern_psf(optics::levin2007_transmittance(), -7.6);
  for (const cv::Size grid : {cv::Size(40, 30), cv::Size(37, 27)}) {
    RealFft2 fft(grid.height, grid.width);
    const DirectOtf direct(grid.height, grid.width);
    const cv::Mat reference = psf_to_otf(psf, fft);
    cv::Mat columns;
    direct.transform_columns(psf, columns);
    const int n = direct.spectrum_cols();
    std::vector<float> k(4 * n);
    for (int u = 0; u <= grid.height / 2; ++u) {
      direct.row_pair(columns, u, k.data(), k.data() + n, k.data() + 2 * n, k.data() + 3 * n);
      const int mirror = direct.mirror_row(u);
      EXPECT_EQ(mirror, (grid.height - u) % grid.height);
      for (int j = 0; j < (mirror != u ? 2 : 1); ++j) {
        const auto* ref = reference.ptr<cv::Vec2f>(j == 0 ? u : mirror);
        for (int v = 0; v < n; ++v) {
          EXPECT_NEAR(k[2 * j * n + v], ref[v][0], 2e-6) << "row " << u << " mirror " << j << " bin " << v;
          EXPECT_NEAR(k[(2 * j + 1) * n + v], ref[v][1], 2e-6)
              << "row " << u << " mirror " << j << " bin " << v;
        }
      }
    }
  }
}

TEST(FftFriendlySize, IsTheSmallestMultipleOfSixteenWithFactorsUpToSeven) {
  auto seven_smooth = [](int m) {
    for (int p : {2, 3, 5, 7})
      while (m % p == 0) m /= p;
    return m == 1;
  };
  for (int n = 1; n <= 3000; ++n) {
    const int m = fft_friendly_size(n);
    ASSERT_GE(m, n);
    ASSERT_EQ(m % 16, 0) << n;
    ASSERT_TRUE(seven_smooth(m)) << n << " -> " << m;
    for (int smaller = m - 16; smaller >= n; smaller -= 16) ASSERT_FALSE(seven_smooth(smaller)) << n;
  }
  // the sizes the 1280×1024 coded pair pads to (margins 23 and 39 px)
  EXPECT_EQ(fft_friendly_size(1024 + 46), 1120);
  EXPECT_EQ(fft_friendly_size(1280 + 78), 1440);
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
