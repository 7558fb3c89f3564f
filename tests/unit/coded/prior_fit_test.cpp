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
#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_images.hpp"

namespace psfcam::pipeline::coded {
namespace {

// What a runner does before its Wiener filters: pad and taper (margin = a 15 px kernel + 8), one
// forward FFT, then the fit on that spectrum.
ImagePriorFit fit_like_a_runner(const cv::Mat& image, double sigma, double band_hi,
                                AlphaFit alpha_fit = AlphaFit::kHeld) {
  double energy = 0;
  cv::Rect roi;
  const cv::Mat padded = pad_and_taper(image, 15 + 8, &roi, &energy);
  RealFft2 fft(padded.rows, padded.cols);
  cv::Mat spectrum;
  fft.forward(padded, spectrum);
  return fit_prior_from_spectrum(spectrum, padded.rows, padded.cols, image.size(), energy, sigma, band_hi,
                                 2.0, alpha_fit);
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

TEST(PriorFit, AnExponentFarFromTwoIsFittedByBic) {
  // 1024² power-law images of exponent 1.4 (flatter than 1/f, like gravel) and 3 (smoother), fitted
  // below a 15 px disk's flat band: 2/1024 … 0.021 cycles/px, 3.4 octaves, eight rings. Held at 2 the
  // log-log residual grows with the slope's error, so BIC keeps the free exponent (measured: BIC
  // lower by 15–30). The slope over the band's few low frequencies scatters, and at 3 its bias
  // follows the padded frame's taper: on the 1120² transform measured 1.41–1.52 and 3.10–3.25 on
  // these seeds, over 16 seeds 1.27–1.54 and 2.94–3.28 (the 1080² transform of an earlier size rule
  // gave 2.68–3.00 at 3, its taper band 20 px narrower), so within 0.3. (At 512² the band spans 2.4
  // octaves and the scatter is ±0.2, with the reflect-and-taper frame flattening it by about as
  // much: why the band must span two octaves.)
  for (double alpha : {1.4, 3.0}) {
    for (int seed = 1; seed <= 3; ++seed) {
      const cv::Mat image = testing::power_law_image({1024, 1024}, alpha, 1e-4, 50 + seed) + 0.5;
      const ImagePriorFit fit =
          fit_like_a_runner(image, 0.0, flat_otf_frequency(disk_psf(15)), AlphaFit::kByBic);
      ASSERT_TRUE(fit.alpha.considered) << fit.to_json().dump();
      EXPECT_TRUE(fit.alpha.fitted) << alpha << " seed " << seed << ": " << fit.to_json().dump();
      EXPECT_LT(fit.alpha.bic_free, fit.alpha.bic_held);
      EXPECT_NEAR(fit.prior.alpha, alpha, 0.3) << seed;
      EXPECT_DOUBLE_EQ(fit.held.alpha, 2.0);
    }
  }
}

TEST(PriorFit, TheOneOverFLawKeepsItsExponent) {
  // Exponent 2 itself: the free slope is 2 up to its scatter, which seldom pays for the parameter.
  // Whichever model BIC keeps, the exponent used is within 0.4 of 2 (where the free one is kept it
  // scatters: measured 1.64–2.26 on these seeds, 1.57–2.26 over 16 seeds, rms 0.22), and on most
  // seeds (at least 5 of 8) the held one is kept (measured in the test's output: 5).
  int held = 0;
  for (int seed = 1; seed <= 8; ++seed) {
    const cv::Mat image = testing::power_law_image({512, 512}, 2.0, 1e-4, 70 + seed) + 0.5;
    const ImagePriorFit fit =
        fit_like_a_runner(image, 0.0, flat_otf_frequency(disk_psf(15)), AlphaFit::kByBic);
    ASSERT_TRUE(fit.alpha.considered);
    EXPECT_NEAR(fit.prior.alpha, 2.0, 0.4) << seed << ": " << fit.to_json().dump();
    held += fit.alpha.fitted ? 0 : 1;
  }
  EXPECT_GE(held, 5);
}

TEST(PriorFit, ABandUnderTwoOctavesHoldsTheExponent) {
  // the 128² image under a 26 px disk: the band is widened to one octave, too narrow for a slope
  const cv::Mat image = testing::power_law_image({128, 128}, 1.4, 1e-3, 31) + 0.5;
  const ImagePriorFit fit = fit_like_a_runner(image, 0.0, flat_otf_frequency(disk_psf(26)), AlphaFit::kByBic);
  EXPECT_FALSE(fit.alpha.considered);
  EXPECT_FALSE(fit.alpha.fitted);
  EXPECT_DOUBLE_EQ(fit.prior.alpha, 2.0);
  EXPECT_NEAR(fit.alpha.band_octaves, 1.0, 1e-9);
}

TEST(PriorFit, TheExponentParameterIsAutoOrANumber) {
  EXPECT_EQ(prior_choice(nlohmann::json::object()).alpha_fit, kAlphaFitByDefault);
  EXPECT_EQ(prior_choice({{"prior_alpha", "auto"}}).alpha_fit, AlphaFit::kByBic);
  const PriorChoice held = prior_choice({{"prior_alpha", 1.8}});
  EXPECT_EQ(held.alpha_fit, AlphaFit::kHeld);
  EXPECT_DOUBLE_EQ(held.alpha, 1.8);
  EXPECT_DOUBLE_EQ(prior_choice({{"prior_alpha", "2.5"}}).alpha, 2.5);
  for (const nlohmann::json& bad :
       {nlohmann::json("steep"), nlohmann::json(0.2), nlohmann::json(9.0), nlohmann::json::array()}) {
    try {
      prior_choice({{"prior_alpha", bad}});
      ADD_FAILURE() << bad.dump() << " was accepted";
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "params.prior_alpha") << e.what();
    }
  }
}

TEST(PriorFit, CodedSingleFitsOrHoldsTheExponentAsAsked) {
  // A 256² image of exponent 1.4 blurred by a 5 px disk: its flat band (2/256 … 0.064) spans three
  // octaves, so by default the exponent is fitted, and the report and its model order say so with
  // both BICs; prior_alpha=2 holds it.
  const cv::Mat t = optics::named_aperture("circular").transmittance;
  const cv::Mat sharp = testing::power_law_image({256, 256}, 1.4, 1e-4, 43) + 0.5;
  const cv::Mat blurred = testing::convolve_with_noise(sharp, pattern_psf(t, 5), 0.002, 44);
  const auto dir =
      std::filesystem::temp_directory_path() / ("psfcam-prior-alpha-" + std::to_string(::getpid()));
  CodedRunContext ctx;
  ctx.sigma = 0.002;
  ctx.params = {{"blur_px", 5}};
  const nlohmann::json fitted = run_coded_single({blurred, t, "circular"}, ctx, dir);
  std::filesystem::remove_all(dir);
  const nlohmann::json& decision = fitted["prior"]["fit"]["alpha_decision"];
  EXPECT_EQ(fitted["prior"]["alpha_parameter"], "auto");
  EXPECT_TRUE(decision["fitted"].get<bool>()) << fitted["prior"].dump();
  EXPECT_NEAR(fitted["prior"]["alpha"].get<double>(), 1.4, 0.35);
  bool in_model_order = false;
  for (const auto& d : fitted["model_order"])
    if (d.value("decision", "") == "prior") in_model_order = d["measured"]["alpha"]["fitted"].get<bool>();
  EXPECT_TRUE(in_model_order) << fitted["model_order"].dump();
  ctx.params["prior_alpha"] = 2;
  const nlohmann::json held = run_coded_single({blurred, t, "circular"}, ctx, dir);
  std::filesystem::remove_all(dir);
  EXPECT_DOUBLE_EQ(held["prior"]["alpha"].get<double>(), 2.0);
  EXPECT_FALSE(held["prior"]["fit"]["alpha_decision"]["considered"].get<bool>());
}

TEST(PriorFit, ThePairSearchHoldsTheExponentAndItsImageTakesTheFittedOne) {
  // A 512² plane of exponent 1.4 at 3 px through the coded pair, fitted below a 4 px blur's flat
  // band (2/512 … 0.08 cycles/px, 4.3 octaves): the depth search keeps α = 2 (its scale fitted at
  // that α) and the all-in-focus image takes the fitted exponent (measured 1.55: the slope over the
  // band scatters by ≈ 0.15 at this size, so within 0.25). With prior_alpha held both keep 2.
  const cv::Mat sharp = testing::power_law_image({512, 512}, 1.4, 2e-5, 61) + 0.5;
  const cv::Mat ta = optics::levin2007_transmittance();
  cv::Mat tb;
  cv::flip(ta, tb, 1);
  const cv::Mat ia = testing::convolve_with_noise(sharp, pattern_psf(ta, 3), 0.002, 62);
  const cv::Mat ib = testing::convolve_with_noise(sharp, pattern_psf(tb, 3), 0.002, 63);
  PairDfdSettings s;
  s.sigma1 = s.sigma2 = 0.002;
  s.value_min = 2, s.value_max = 4, s.fine_step = 1.0;
  s.register_pair = false;
  s.fit_prior = true;
  const PairDfdResult fitted = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  EXPECT_DOUBLE_EQ(fitted.prior.alpha, 2.0);
  EXPECT_NEAR(fitted.image_prior.alpha, 1.4, 0.25) << fitted.report["prior_fit"].dump();
  s.prior_alpha_fit = AlphaFit::kHeld;
  const PairDfdResult held = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  EXPECT_DOUBLE_EQ(held.image_prior.alpha, 2.0);
  EXPECT_DOUBLE_EQ(held.prior.scale, fitted.prior.scale);  // the same search
}

}  // namespace
}  // namespace psfcam::pipeline::coded
