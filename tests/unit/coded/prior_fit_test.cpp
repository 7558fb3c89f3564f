// The prior fitted from an image's own spectrum (prior_fit.hpp) against images whose power
// spectrum is known exactly: scale·|ξ|^−2 Gaussian noise (tests/support power_law_image).
#include "psfcam/pipeline/coded/prior_fit.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <numbers>
#include <stdexcept>
#include <string>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/coded_runs.hpp"
#include "psfcam/pipeline/coded/deconvolution.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_images.hpp"

namespace psfcam::pipeline::coded {
namespace {

// What a runner does before its Wiener filters: pad and taper (margin = a 15 px kernel + 8), one
// forward FFT, then the fit on that spectrum.
ImagePriorFit fit_like_a_runner(const cv::Mat& image, double sigma, double band_hi) {
  double energy = 0;
  cv::Rect roi;
  const cv::Mat padded = pad_and_taper(image, 15 + 8, &roi, &energy);
  RealFft2 fft(padded.rows, padded.cols);
  cv::Mat spectrum;
  fft.forward(padded, spectrum);
  return fit_prior_from_spectrum(spectrum, padded.rows, padded.cols, image.size(), energy, sigma, band_hi);
}

cv::Mat disk_psf(double blur_px) {
  return pattern_psf(optics::named_aperture("circular").transmittance, blur_px);
}

TEST(PriorFit, FlatOtfFrequencyOfADiskFollowsItsDiameter) {
  // a disk of diameter b has var_x + var_y = b²/8, so (2/π)·√0.25 / b; area sampling adds
  // ≈ 1/6 px² of variance, under 1 % at 15 px
  for (double b : {15.0, 26.0})
    EXPECT_NEAR(flat_otf_frequency(disk_psf(b)) * b, 1.0 / std::numbers::pi, 0.01) << b;
  cv::Mat delta(3, 3, CV_32F, cv::Scalar(0));
  delta.at<float>(1, 1) = 1;
  EXPECT_TRUE(std::isinf(flat_otf_frequency(delta)));
}

TEST(PriorFit, RecoversTheScaleOfAPowerLawImage) {
  // 512² image, band 2/512 … 0.021 cycles/px (a 15 px disk's flat band): about 160 independent
  // frequencies (the half spectrum's mirror bins are copies), each |F|² exponentially distributed,
  // so one image's estimate scatters by ≈ 1/√160 = 8 %; 25 % is three of those (measured
  // 0.95–1.23). The mean of four seeds (scatter 4 %) must be within 12 %: measured 1.09 here and
  // 1.04 over 16 seeds (the taper leaks a little of the steep low end into the band).
  for (double scale : {1e-3, 4e-5}) {
    double sum = 0;
    for (int seed = 1; seed <= 4; ++seed) {
      const cv::Mat image = testing::power_law_image({512, 512}, 2.0, scale, seed) + 0.5;
      const ImagePriorFit fit = fit_like_a_runner(image, 0.0, flat_otf_frequency(disk_psf(15)));
      EXPECT_NEAR(fit.prior.scale / scale, 1.0, 0.25) << scale << " seed " << seed;
      EXPECT_DOUBLE_EQ(fit.prior.alpha, 2.0);
      EXPECT_FALSE(fit.band_widened);
      EXPECT_GE(fit.rings_used, 6);
      sum += fit.prior.scale / scale;
    }
    EXPECT_NEAR(sum / 4, 1.0, 0.12) << scale;
  }
}

TEST(PriorFit, SubtractsTheNoisePower) {
  // Up to 0.4 cycles/px with σ = 0.03: the noise (9e-4) is as large as A at |ξ| = 0.21 (4e-5/0.045)
  // and most of the band's frequencies lie above that, so an uncorrected fit is far too high. The
  // band has ~10⁵ frequencies: with σ² subtracted the scale comes back within 15 % (measured 1.08;
  // the low rings, few frequencies each, carry most of the scatter); without, it is at least 1.5×
  // too high (measured 2.6).
  const double scale = 4e-5, sigma = 0.03;
  cv::Mat image = testing::power_law_image({512, 512}, 2.0, scale, 11) + 0.5;
  cv::Mat noise(image.size(), CV_32F);
  cv::RNG(12).fill(noise, cv::RNG::NORMAL, 0.0, sigma);
  image += noise;
  const ImagePriorFit corrected = fit_like_a_runner(image, sigma, 0.4);
  EXPECT_NEAR(corrected.prior.scale / scale, 1.0, 0.15);
  EXPECT_NEAR(corrected.noise_power, sigma * sigma, 1e-12);
  const ImagePriorFit uncorrected = fit_like_a_runner(image, 0.0, 0.4);
  EXPECT_GT(uncorrected.prior.scale / scale, 1.5);
}

TEST(PriorFit, ABlurredImageIsFittedBelowItsFlatBand) {
  // The image blurred by a 15 px disk and noisy (σ = 0.005, the staircase's): in its flat band the
  // disk keeps |K|² ≥ 0.78, about 0.9 on average, so the scale comes out low by ~10 % plus the
  // 8 % scatter of one 512² image. Bounds: 0.65–1.1 of the truth (measured 0.86). A fit up to
  // 0.4 cycles/px reads the blur as missing power (measured 0.0013 of the truth).
  const double scale = 4e-5;
  const cv::Mat sharp = testing::power_law_image({512, 512}, 2.0, scale, 21) + 0.5;
  const cv::Mat blurred = testing::convolve_with_noise(sharp, disk_psf(15), 0.005, 22);
  const ImagePriorFit fit = fit_like_a_runner(blurred, 0.005, flat_otf_frequency(disk_psf(15)));
  EXPECT_GT(fit.prior.scale / scale, 0.65);
  EXPECT_LT(fit.prior.scale / scale, 1.1);
  const ImagePriorFit wide = fit_like_a_runner(blurred, 0.005, 0.4);
  EXPECT_LT(wide.prior.scale / scale, 0.5);
}

TEST(PriorFit, WidensABandTheBlurLeavesTooNarrow) {
  // 128² image: band_lo = 2/128 = 0.0156 is above a 26 px disk's flat band (0.0122)
  const cv::Mat image = testing::power_law_image({128, 128}, 2.0, 1e-3, 31) + 0.5;
  const ImagePriorFit fit = fit_like_a_runner(image, 0.0, flat_otf_frequency(disk_psf(26)));
  EXPECT_TRUE(fit.band_widened);
  EXPECT_DOUBLE_EQ(fit.band_hi, 2 * fit.band_lo);
  // ~30 independent frequencies: 1/√30 = 18 % scatter; 50 % is under three of those (measured 0.83)
  EXPECT_NEAR(fit.prior.scale / 1e-3, 1.0, 0.5);
}

TEST(PriorFit, AFlatImageCannotBeFitted) {
  const cv::Mat flat(64, 64, CV_32F, cv::Scalar(0.5));
  EXPECT_THROW(fit_like_a_runner(flat, 0.005, 0.1), std::invalid_argument);
  // and the deblurrer keeps its fixed prior instead of failing
  DeblurSettings s;
  s.fit_prior = true;
  s.prior_fit_band_hi = 0.1;
  Deblurrer d(flat, 15, s);
  EXPECT_FALSE(d.prior_fit().has_value());
  EXPECT_DOUBLE_EQ(d.prior().scale, NaturalImagePrior{}.scale);
}

TEST(PriorFit, TheRunnersParameterIsAutoOrANumber) {
  EXPECT_EQ(prior_choice(nlohmann::json::object()).fit, kPriorFitByDefault);
  EXPECT_TRUE(prior_choice({{"prior_scale", "auto"}}).fit);
  const PriorChoice fixed = prior_choice({{"prior_scale", "4e-5"}});
  EXPECT_FALSE(fixed.fit);
  EXPECT_DOUBLE_EQ(fixed.scale, 4e-5);
  EXPECT_DOUBLE_EQ(prior_choice({{"prior_scale", 2e-4}}).scale, 2e-4);
  EXPECT_THROW(prior_choice({{"prior_scale", "fit"}}), PipelineError);
  EXPECT_THROW(prior_choice({{"prior_scale", "1e-3x"}}), PipelineError);
  EXPECT_THROW(prior_choice({{"prior_scale", 0.0}}), PipelineError);
}

TEST(PriorFit, CodedSingleReportsTheFittedPrior) {
  // A 256² power-law image of scale 4e-5 blurred by a 9 px disk, deblurred at its known blur with
  // prior_scale=auto: the report names the fitted prior and its band. One image of this size
  // scatters by ~15 % and the blur lowers it by up to ~20 %: 0.5–1.3 of the truth (measured 0.96).
  const cv::Mat t = optics::named_aperture("circular").transmittance;
  const cv::Mat sharp = testing::power_law_image({256, 256}, 2.0, 4e-5, 41) + 0.5;
  const cv::Mat blurred = testing::convolve_with_noise(sharp, pattern_psf(t, 9), 0.005, 42);
  CodedRunContext ctx;
  ctx.params = {{"blur_px", 9}, {"prior_scale", "auto"}};
  const auto dir =
      std::filesystem::temp_directory_path() / ("psfcam-prior-fit-" + std::to_string(::getpid()));
  const nlohmann::json report = run_coded_single({blurred, t, "circular"}, ctx, dir);
  std::filesystem::remove_all(dir);
  ASSERT_EQ(report["prior"]["source"], "fitted") << report.dump();
  EXPECT_EQ(report["prior"]["parameter"], "auto");
  const double scale = report["prior"]["scale"].get<double>();
  EXPECT_GT(scale / 4e-5, 0.5);
  EXPECT_LT(scale / 4e-5, 1.3);
  EXPECT_DOUBLE_EQ(report["prior"]["fit"]["scale"].get<double>(), scale);
}

}  // namespace
}  // namespace psfcam::pipeline::coded
