#include "psfcam/pipeline/coded/deconvolution.hpp"

#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "psfcam/optics/aperture.hpp"
#include "synthetic_images.hpp"

using namespace psfcam::pipeline::coded;
namespace optics = psfcam::optics;

namespace {

// A texture with a roughly 1/f spectrum: white noise summed over octave Gaussian scales.
cv::Mat texture(int rows, int cols, int seed) {
  return psfcam::testing::octave_texture(rows, cols, seed, {0.5, 1.0, 2.0, 4.0, 8.0, 16.0});
}

// image = sharp ⊗ psf (true convolution: filter2D correlates, so it gets the flipped kernel).
cv::Mat blur(const cv::Mat& sharp, const cv::Mat& psf, double sigma, int seed) {
  return psfcam::testing::convolve_with_noise(sharp, psf, sigma, seed);
}

double rmse(const cv::Mat& a, const cv::Mat& b, int border = 0) {
  const cv::Rect r(border, border, a.cols - 2 * border, a.rows - 2 * border);
  return cv::norm(a(r), b(r), cv::NORM_L2) / std::sqrt(double(r.area()));
}

cv::Mat l_pattern() {
  // Strongly asymmetric: an L of open cells.
  cv::Mat t(5, 5, CV_32FC1, cv::Scalar(0));
  t.col(0).setTo(1);
  t.row(4).setTo(1);
  t.at<float>(0, 4) = 1;
  return t;
}

}  // namespace

TEST(WienerPrior, RecoversAsymmetricBlurAndNeedsTheRightOrientation) {
  const cv::Mat sharp = texture(96, 96, 1);
  const cv::Mat psf = pattern_psf(l_pattern(), 9.0);
  const cv::Mat img = blur(sharp, psf, 0.002, 2);
  DeblurSettings s;
  s.sigma = 0.002;
  const cv::Mat good = deblur(img, psf, s);
  cv::Mat rotated;
  cv::flip(psf, rotated, -1);  // the kernel of the other side of the focal plane
  const cv::Mat bad = deblur(img, rotated, s);
  const double e_blur = rmse(img, sharp, 8), e_good = rmse(good, sharp, 8), e_bad = rmse(bad, sharp, 8);
  EXPECT_LT(e_good, 0.75 * e_blur);  // deblurring must remove a good part of the blur error
  EXPECT_LT(e_good, 0.8 * e_bad);    // and the conjugate/orientation must matter
}

TEST(WienerPrior, PaddingAndTaperStopRingingFromTheBorders) {
  // Non-periodic content (a ramp) makes an untapered FFT see a step at the frame edge.
  cv::Mat sharp = texture(80, 80, 3);
  for (int y = 0; y < sharp.rows; ++y) sharp.row(y) += 0.3 * y / sharp.rows - 0.15;
  const cv::Mat psf = pattern_psf(optics::circular_transmittance(15), 7.0);
  const cv::Mat img = blur(sharp, psf, 0.002, 4);
  DeblurSettings padded;
  padded.sigma = 0.002;
  DeblurSettings bare = padded;
  bare.margin_px = 1;  // (almost) no padding
  const cv::Rect band(0, 0, 80, 6);
  EXPECT_LT(rmse(deblur(img, psf, padded)(band), sharp(band)),
            rmse(deblur(img, psf, bare)(band), sharp(band)));
}

TEST(Deblur, BaselinesRunThroughTheSamePathAndImproveOnTheBlur) {
  const cv::Mat sharp = texture(80, 80, 5);
  const cv::Mat psf = pattern_psf(optics::levin2007_transmittance(), 9.0);
  const cv::Mat img = blur(sharp, psf, 0.002, 6);
  for (DeblurMethod m : {DeblurMethod::kWienerScalar, DeblurMethod::kRichardsonLucy}) {
    DeblurSettings s;
    s.method = m;
    s.sigma = 0.002;
    EXPECT_LT(rmse(deblur(img, psf, s), sharp, 8), rmse(img, sharp, 8)) << to_string(m);
  }
}

TEST(Deblur, CodedPatternBeatsTheCircularApertureAtTheSameExposure) {
  // Same exposure: each image's noise is σ_open / light (read noise after normalising), so the
  // darker coded pattern pays for its light loss. σ_open = 0.002, blur 11 px.
  const cv::Mat sharp = texture(96, 96, 7);
  const cv::Mat coded = optics::levin2007_transmittance();
  const cv::Mat disk = optics::circular_transmittance(33);
  auto error_of = [&](const cv::Mat& t, int seed) {
    const double sigma = 0.002 / std::sqrt(optics::open_fraction(t));  // shot-noise scaling
    const cv::Mat psf = pattern_psf(t, 11.0);
    DeblurSettings s;
    s.sigma = sigma;
    return rmse(deblur(blur(sharp, psf, sigma, seed), psf, s), sharp, 8);
  };
  EXPECT_LT(error_of(coded, 8), error_of(disk, 8));
}

TEST(DeblurSearch, FindsTheBlurSizeByTheEvidence) {
  const cv::Mat sharp = texture(96, 96, 9);
  const cv::Mat t = optics::levin2007_transmittance();
  const cv::Mat img = blur(sharp, pattern_psf(t, 9.0), 0.003, 10);
  DeblurSettings s;
  s.sigma = 0.003;
  std::vector<double> blurs;
  for (double b = 3; b <= 15; b += 1) blurs.push_back(b);
  const BlurSearch r = deblur_search(img, t, blurs, s);
  EXPECT_NEAR(r.best_blur_px, 9.0, 1.0);
  EXPECT_EQ(r.energy.size(), blurs.size());
}
