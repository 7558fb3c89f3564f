#include "psfcam/optics/prior.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <opencv2/core.hpp>
#include <stdexcept>
#include <vector>

namespace psfcam::optics {
namespace {

// A random image whose expected per-pixel power spectrum is exactly A = scale·|ξ|^−α: white Gaussian
// noise (E|DFT|²/n = 1) shaped by sqrt(A) in the Fourier domain, zero mean.
cv::Mat power_law_image(cv::Size size, double alpha, double scale, cv::RNG& rng) {
  cv::Mat noise(size, CV_32F);
  rng.fill(noise, cv::RNG::NORMAL, 0.0, 1.0);
  cv::Mat spectrum;
  cv::dft(noise, spectrum, cv::DFT_COMPLEX_OUTPUT);
  cv::Mat amplitude;
  cv::sqrt(prior_power_spectrum(size, {alpha, scale}), amplitude);
  amplitude.at<float>(0, 0) = 0;
  cv::Mat planes[2];
  cv::split(spectrum, planes);
  planes[0] = planes[0].mul(amplitude);
  planes[1] = planes[1].mul(amplitude);
  cv::merge(planes, 2, spectrum);
  cv::Mat image;
  cv::dft(spectrum, image, cv::DFT_INVERSE | cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
  return image;
}

TEST(Prior, PowerSpectrumFollowsDftLayout) {
  const cv::Size size(10, 8);
  const PowerLawPrior prior{2.0, 1e-3};
  const cv::Mat a = prior_power_spectrum(size, prior);
  ASSERT_EQ(a.type(), CV_32F);
  ASSERT_EQ(a.size(), size);
  // Column 1 and column 9 (= −1) are the same |ξ| = 1/10; row 4 is the Nyquist row |ξ| = 1/2.
  EXPECT_NEAR(a.at<float>(0, 1), 1e-3 * std::pow(0.1, -2.0), 1e-4);
  EXPECT_FLOAT_EQ(a.at<float>(0, 1), a.at<float>(0, 9));
  EXPECT_NEAR(a.at<float>(4, 0), 1e-3 * std::pow(0.5, -2.0), 1e-7);
  EXPECT_NEAR(a.at<float>(3, 2), 1e-3 * std::pow(0.375 * 0.375 + 0.2 * 0.2, -1.0), 1e-6);
  // Zero frequency: A at half the lowest grid frequency, 1/20.
  EXPECT_NEAR(a.at<float>(0, 0), 1e-3 * std::pow(0.05, -2.0), 1e-3);
  EXPECT_THROW(prior_power_spectrum(size, {std::nan(""), 1.0}), std::invalid_argument);
}

TEST(Prior, FitRecoversExponentAndScaleOfSyntheticImages) {
  // Four 128² images: ~50k frequencies in the fit band; the sparse low rings scatter by ~10 % and
  // the Hann window smears the steep low end, so α comes out within ~0.035 and the scale within
  // ~5 % (measured with this seed). Allow 0.06 on α and 15 % on the scale.
  cv::RNG rng(1234);
  for (double alpha : {1.4, 2.0, 2.8}) {
    std::vector<cv::Mat> images;
    for (int k = 0; k < 4; ++k) images.push_back(power_law_image({128, 128}, alpha, 2e-3, rng));
    const PriorFit fit = fit_prior_exponent(images);
    EXPECT_NEAR(fit.prior.alpha, alpha, 0.06) << alpha;
    EXPECT_NEAR(fit.prior.scale / 2e-3, 1.0, 0.15) << alpha;
    EXPECT_GT(fit.bins_used, 15);
    EXPECT_LT(fit.rms_log_residual, 0.1);
  }
}

TEST(Prior, FitAcceptsIntegerImagesInTheirFullRange) {
  cv::RNG rng(7);
  cv::Mat image = power_law_image({96, 80}, 2.0, 1e-4, rng) + 0.5;
  cv::Mat image16;
  image.convertTo(image16, CV_16U, 65535.0);
  const PriorFit from_float = fit_prior_exponent({image});
  const PriorFit from_u16 = fit_prior_exponent({image16});
  EXPECT_NEAR(from_u16.prior.alpha, from_float.prior.alpha, 1e-3);
  EXPECT_NEAR(from_u16.prior.scale / from_float.prior.scale, 1.0, 1e-2);
}

TEST(Prior, FitRejectsBadInput) {
  EXPECT_THROW(fit_prior_exponent({}), std::invalid_argument);
  EXPECT_THROW(fit_prior_exponent({cv::Mat(8, 8, CV_32F, cv::Scalar(0.5))}), std::invalid_argument);
  EXPECT_THROW(fit_prior_exponent({cv::Mat(32, 32, CV_32FC3)}), std::invalid_argument);
  // A flat image has no power at all.
  EXPECT_THROW(fit_prior_exponent({cv::Mat(32, 32, CV_32F, cv::Scalar(0.5))}), std::invalid_argument);
}

}  // namespace
}  // namespace psfcam::optics
