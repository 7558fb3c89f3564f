#include "psfcam/optics/psf.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

namespace psfcam::optics {
namespace {

struct Moments {
  double sum = 0, cx = 0, cy = 0, var_x = 0, var_y = 0;
};

// Energy, centroid (relative to the centre pixel) and variances of a kernel.
Moments moments(const cv::Mat& psf) {
  Moments m;
  const int c = psf.rows / 2;
  for (int i = 0; i < psf.rows; ++i)
    for (int j = 0; j < psf.cols; ++j) {
      const double v = psf.at<float>(i, j);
      m.sum += v;
      m.cx += v * (j - c);
      m.cy += v * (i - c);
    }
  m.cx /= m.sum;
  m.cy /= m.sum;
  for (int i = 0; i < psf.rows; ++i)
    for (int j = 0; j < psf.cols; ++j) {
      const double v = psf.at<float>(i, j);
      m.var_x += v * (j - c - m.cx) * (j - c - m.cx);
      m.var_y += v * (i - c - m.cy) * (i - c - m.cy);
    }
  m.var_x /= m.sum;
  m.var_y /= m.sum;
  return m;
}

cv::Mat corner_pattern() {
  // 3×3, only the top-left cell open: orientation is visible in the PSF.
  cv::Mat p = cv::Mat::zeros(3, 3, CV_32F);
  p.at<float>(0, 0) = 1;
  return p;
}

TEST(Psf, ShapesHaveUnitEnergyOddSideAndCentroidAtOffset) {
  // Pixel-centre moments of an area-sampled shape differ from its true centroid by w(1 − w)/2-type
  // terms from the partially covered pixels at its edges. They vanish for a box of integer side (the
  // two edge terms cancel), checked to float precision, and for a smooth Gaussian (Poisson-summation
  // error ~exp(−2π²σ²)), whose ±4σ cut tails (mass ~6e-5, lever ~7 px) leave < 5e-4; a disc and a ring keep a
  // bias below 1/8 px times their edge energy (~0.1 here), checked at 5e-3.
  const cv::Point2d offset(0.3, -0.45);
  const cv::Mat ring = [] {
    cv::Mat p = cv::Mat::ones(5, 5, CV_32F);
    p.at<float>(2, 2) = 0;
    return p;
  }();
  struct Case {
    cv::Mat psf;
    double centroid_tolerance;
  };
  for (const Case& c : {Case{gaussian_psf(1.7, offset), 5e-4},
                        Case{aperture_psf(cv::Mat::ones(3, 3, CV_32F), -9.0, offset), 1e-4},
                        Case{pillbox_psf(7.3, offset), 5e-3}, Case{aperture_psf(ring, -9.0, offset), 5e-3},
                        Case{aperture_psf(ring, 9.0, offset), 5e-3}}) {
    EXPECT_EQ(c.psf.type(), CV_32F);
    EXPECT_EQ(c.psf.rows % 2, 1);
    EXPECT_EQ(c.psf.rows, c.psf.cols);
    const Moments m = moments(c.psf);
    EXPECT_NEAR(m.sum, 1.0, 1e-5);  // float storage: covers the sum of a few hundred float roundings
    EXPECT_NEAR(m.cx, offset.x, c.centroid_tolerance);
    EXPECT_NEAR(m.cy, offset.y, c.centroid_tolerance);
  }
  // Without offset a point-symmetric shape is centred exactly.
  const Moments centred = moments(pillbox_psf(6.1));
  EXPECT_NEAR(centred.cx, 0.0, 1e-6);
  EXPECT_NEAR(centred.cy, 0.0, 1e-6);
}

TEST(Psf, PillboxPixelsEqualExactDiscAreas) {
  // Reference by independent brute force: count points of a 400×400 sub-grid per pixel inside the disc.
  // Its error is ~perimeter-within-pixel / 400 ≈ 1/400 of a pixel area, so compare at 4e-3 of a pixel area.
  const double d = 5.2, r = d / 2;
  const cv::Point2d off(0.37, 0.11);
  const cv::Mat psf = pillbox_psf(d, off);
  const int c = psf.rows / 2, ss = 400;
  const double disc_area = M_PI * r * r;
  for (int i = 0; i < psf.rows; ++i)
    for (int j = 0; j < psf.cols; ++j) {
      int inside = 0;
      for (int a = 0; a < ss; ++a)
        for (int b = 0; b < ss; ++b) {
          const double x = j - c - 0.5 + (b + 0.5) / ss - off.x, y = i - c - 0.5 + (a + 0.5) / ss - off.y;
          inside += x * x + y * y <= r * r;
        }
      EXPECT_NEAR(psf.at<float>(i, j) * disc_area, static_cast<double>(inside) / (ss * ss), 4e-3)
          << i << "," << j;
    }
}

TEST(Psf, PillboxClosedFormCases) {
  // Disc of diameter 1 inscribed in the centre pixel: all energy there.
  EXPECT_NEAR(pillbox_psf(1.0).at<float>(0, 0), 1.0f, 1e-6);
  // Disc of diameter 3: the centre pixel lies fully inside, so it holds 1/(π·1.5²) of the energy.
  const cv::Mat psf = pillbox_psf(3.0);
  EXPECT_EQ(psf.rows, 3);
  EXPECT_NEAR(psf.at<float>(1, 1), 1.0 / (M_PI * 2.25), 1e-6);
  // Diameter 0 is a point in the pixel holding the centre.
  const cv::Mat point = pillbox_psf(0.0, {0.7, 0.0});
  EXPECT_EQ(point.rows, 3);
  EXPECT_FLOAT_EQ(point.at<float>(1, 2), 1.0f);
}

TEST(Psf, GaussianStdRecoveredFromSampledKernel) {
  // Integrating over a pixel adds the box's variance 1/12; ±4σ truncation removes ~0.1 % of the
  // variance. Recover σ within 0.3 %.
  for (double std_px : {0.8, 1.5, 3.0, 6.0}) {
    const Moments m = moments(gaussian_psf(std_px, {0.25, 0.0}));
    EXPECT_NEAR(std::sqrt(m.var_x - 1.0 / 12), std_px, 3e-3 * std_px) << std_px;
    EXPECT_NEAR(std::sqrt(m.var_y - 1.0 / 12), std_px, 3e-3 * std_px) << std_px;
  }
}

TEST(Psf, PatternRotatesBehindTheFocalPlane) {
  // In front (negative): open cell stays top-left; behind (positive): rotated 180° to bottom-right.
  const cv::Mat front = aperture_psf(corner_pattern(), -9.0);
  const cv::Mat behind = aperture_psf(corner_pattern(), 9.0);
  ASSERT_EQ(front.rows, 9);
  EXPECT_NEAR(front.at<float>(1, 1), 1.0f / 9, 1e-6);
  EXPECT_NEAR(front.at<float>(7, 7), 0.0f, 1e-9);
  EXPECT_NEAR(behind.at<float>(7, 7), 1.0f / 9, 1e-6);
  EXPECT_NEAR(behind.at<float>(1, 1), 0.0f, 1e-9);
  const Moments mf = moments(front), mb = moments(behind);
  EXPECT_NEAR(mf.cx, -3.0, 1e-4);
  EXPECT_NEAR(mb.cy, 3.0, 1e-4);
}

TEST(Psf, OpenPatternIsAnAreaSampledSquare) {
  // A 4.5 px open square centred on a pixel centre: 3×3 full pixels (each 1/20.25), edges half, corners
  // quarter.
  const cv::Mat psf = aperture_psf(cv::Mat::ones(7, 7, CV_32F), 4.0 + 0.5 + 0.5);  // 5 px frame
  ASSERT_EQ(psf.rows, 5);
  EXPECT_NEAR(psf.at<float>(2, 2), 1.0 / 25, 1e-6);
  const cv::Mat half =
      aperture_psf(cv::Mat::ones(2, 2, CV_32F), 4.0);  // frame ±2 px: edge pixels half covered
  ASSERT_EQ(half.rows, 5);
  EXPECT_NEAR(half.at<float>(2, 2), 1.0 / 16, 1e-6);
  EXPECT_NEAR(half.at<float>(0, 2), 0.5 / 16, 1e-6);
  EXPECT_NEAR(half.at<float>(0, 0), 0.25 / 16, 1e-6);
}

TEST(Psf, GivenSizeIsKeptAndRenormalised) {
  const cv::Mat psf = pillbox_psf(12.0, {}, 5);
  EXPECT_EQ(psf.rows, 5);
  EXPECT_NEAR(cv::sum(psf)[0], 1.0, 1e-5);
  EXPECT_THROW(pillbox_psf(3.0, {}, 4), std::invalid_argument);
  EXPECT_THROW(pillbox_psf(-1.0), std::invalid_argument);
  EXPECT_THROW(gaussian_psf(std::nan("")), std::invalid_argument);
  cv::Mat bad = cv::Mat::ones(3, 3, CV_32F) * 2;
  EXPECT_THROW(aperture_psf(bad, 5.0), std::invalid_argument);
  EXPECT_THROW(aperture_psf(cv::Mat::zeros(3, 3, CV_32F), 5.0), std::invalid_argument);
}

TEST(Otf, DeltaHasUnitTransferFunction) {
  const cv::Mat otf = psf_to_otf(pillbox_psf(0.0), cv::Size(17, 12));
  ASSERT_EQ(otf.type(), CV_32FC2);
  ASSERT_EQ(otf.size(), cv::Size(17, 12));
  for (int i = 0; i < otf.rows; ++i)
    for (int j = 0; j < otf.cols; ++j) {
      EXPECT_FLOAT_EQ(otf.at<cv::Vec2f>(i, j)[0], 1.0f);
      EXPECT_FLOAT_EQ(otf.at<cv::Vec2f>(i, j)[1], 0.0f);
    }
}

TEST(Otf, ConvolutionThroughOtfMatchesDirectConvolution) {
  // An asymmetric kernel: multiplying DFTs must equal circular convolution computed by hand.
  const cv::Mat psf = aperture_psf(corner_pattern(), -3.0, {0.4, 0.2});
  cv::Mat image(15, 19, CV_32F);
  cv::randu(image, 0.0, 1.0);
  cv::Mat spectrum, product, via_otf;
  cv::dft(image, spectrum, cv::DFT_COMPLEX_OUTPUT);
  cv::mulSpectrums(spectrum, psf_to_otf(psf, image.size()), product, 0);
  cv::dft(product, via_otf, cv::DFT_INVERSE | cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
  const int c = psf.rows / 2;
  double max_err = 0;
  for (int y = 0; y < image.rows; ++y)
    for (int x = 0; x < image.cols; ++x) {
      double direct = 0;  // (f ⊗ k)(x) = Σ k(u) f(x − u), u relative to the kernel centre
      for (int i = 0; i < psf.rows; ++i)
        for (int j = 0; j < psf.cols; ++j) {
          const int sy = ((y - (i - c)) % image.rows + image.rows) % image.rows;
          const int sx = ((x - (j - c)) % image.cols + image.cols) % image.cols;
          direct += psf.at<float>(i, j) * image.at<float>(sy, sx);
        }
      max_err = std::max(max_err, std::abs(direct - via_otf.at<float>(y, x)));
    }
  EXPECT_LT(max_err, 1e-5);  // float DFT round trip
  EXPECT_THROW(psf_to_otf(pillbox_psf(30.0), cv::Size(16, 16)), std::invalid_argument);
}

TEST(DiffractionPsf, UnitEnergyAndCentroidAtOffset) {
  DiffractionOptics optics;
  const cv::Point2d offset(0.3, -0.2);
  const cv::Mat psf = diffraction_psf(cv::Mat::ones(8, 8, CV_32F), -4.0, optics, offset);
  EXPECT_EQ(psf.rows % 2, 1);
  const Moments m = moments(psf);
  EXPECT_NEAR(m.sum, 1.0, 1e-5);
  // The sinc² tails of a square pupil are cut at the kernel edge, which biases the centroid a little.
  EXPECT_NEAR(m.cx, offset.x, 0.05);
  EXPECT_NEAR(m.cy, offset.y, 0.05);
}

TEST(DiffractionPsf, ApproachesGeometricPsfAsWavelengthShrinks) {
  // Fresnel ringing at the shadow edges has a width ~sqrt(λ·Δ), Δ ≈ b·N the defocus distance
  // (≈ 1.4 px at 200 nm for a 16 px blur), so the wave PSF tends to the geometric one as λ → 0, and
  // after smoothing both by σ = 1.5 px (which hides the ringing, not the shape) they agree to L1 < 0.1
  // (unit-energy kernels: L1 lies in [0, 2]).
  DiffractionOptics visible, ultraviolet;
  ultraviolet.wavelength_nm = 200;
  for (double blur : {-16.0, 16.0}) {
    const cv::Mat geometric = aperture_psf(corner_pattern(), blur);
    const cv::Mat wave_visible = diffraction_psf(corner_pattern(), blur, visible, {}, geometric.rows);
    const cv::Mat wave_uv = diffraction_psf(corner_pattern(), blur, ultraviolet, {}, geometric.rows);
    EXPECT_LT(cv::norm(geometric, wave_uv, cv::NORM_L1), cv::norm(geometric, wave_visible, cv::NORM_L1))
        << blur;
    cv::Mat g_smooth, w_smooth;
    cv::GaussianBlur(geometric, g_smooth, {0, 0}, 1.5);
    cv::GaussianBlur(wave_uv, w_smooth, {0, 0}, 1.5);
    EXPECT_LT(cv::norm(g_smooth, w_smooth, cv::NORM_L1), 0.1) << blur;
    // The orientation must agree with the geometric convention: centroid on the same side.
    EXPECT_GT(moments(wave_visible).cx * moments(geometric).cx, 0) << blur;
    EXPECT_GT(moments(wave_visible).cy * moments(geometric).cy, 0) << blur;
  }
}

TEST(DiffractionPsf, InFocusSpotGrowsWithFNumber) {
  DiffractionOptics optics;
  optics.pixel_pitch_um = 1.0;
  optics.f_number = 2.0;
  const double narrow = moments(diffraction_psf(cv::Mat::ones(1, 1, CV_32F), 0.0, optics, {}, 15)).var_x;
  optics.f_number = 8.0;
  const double wide = moments(diffraction_psf(cv::Mat::ones(1, 1, CV_32F), 0.0, optics, {}, 15)).var_x;
  EXPECT_GT(wide, 2 * narrow);
  EXPECT_NEAR(airy_diameter_px(optics), 2.44 * 0.55 * 8.0, 1e-9);
}

}  // namespace
}  // namespace psfcam::optics
