#include "psfcam/pipeline/coded/pair_spacing.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <numbers>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/coded_runs.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"
#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "psfcam/pipeline/report.hpp"
#include "synthetic_images.hpp"

using namespace psfcam::pipeline::coded;
using psfcam::pipeline::PipelineError;
namespace optics = psfcam::optics;

namespace {

// The coded pair of the other tests: Levin's pattern and its mirror image.
struct CodedPairPatterns {
  cv::Mat a = optics::levin2007_transmittance();
  cv::Mat b;
  CodedPairPatterns() { cv::flip(a, b, 1); }
};

PairDfdSettings range_settings(double lo, double hi, double sigma) {
  PairDfdSettings s;
  s.value_min = lo;
  s.value_max = hi;
  s.sigma1 = s.sigma2 = sigma;
  return s;
}

}  // namespace

// μ is M/σ squared: the same number PairCriterion gives as M for one σ (same_sigma, photomask),
// on the same 64² grid and prior.
TEST(PairSpacing, SeparationIsTheSquareOfThePairCriterionOverSigma) {
  const CodedPairPatterns p;
  PairSettings ps;
  ps.sigma = 0.005;
  ps.blur_px = 12.0;
  ps.noise = NoiseModel::kSameSigma;
  ps.c_min = 0.9, ps.c_max = 1.1, ps.c_step = 0.1;  // d = 10.8 and 13.2
  PairCriterion pc(ps);
  const PairCurve curve = pc.curve(p.a, p.b);
  ASSERT_EQ(curve.m.size(), 2u);
  PairSeparation sep(p.a, p.b, same_focus_blur_map(), 0.005, 0.005, ps.prior, 64);
  EXPECT_NEAR(std::sqrt(sep.mu(10.8, 12.0)) * 0.005, curve.m[0], 0.02 * curve.m[0]);
  EXPECT_NEAR(std::sqrt(sep.mu(13.2, 12.0)) * 0.005, curve.m[1], 0.02 * curve.m[1]);
  EXPECT_NEAR(sep.mu(12.0, 12.0), 0.0, 1e-9);
  // grows with the distance from the true blur (near it: ∝ δ²)
  EXPECT_GT(sep.mu(13.0, 12.0), 2.0 * sep.mu(12.5, 12.0));
}

// The bank's optimised pair (pair-A, pair-B), image B's noise from its light (shot noise).
struct BankPair {
  cv::Mat a = load("pair-A"), b = load("pair-B");
  static cv::Mat load(const char* name) {
    return optics::load_aperture(std::string(PSFCAM_SOURCE_DIR) + "/config/apertures/" + name + ".json")
        .transmittance;
  }
  PairDfdSettings settings(double lo, double hi, double sigma) const {
    PairDfdSettings s = range_settings(lo, hi, sigma);
    s.sigma2 = effective_sigma(sigma, cv::mean(b)[0] / cv::mean(a)[0], NoiseModel::kShot);
    return s;
  }
};

// `finer` resolves every sampled d* in a shorter step than `coarser` (equal only where both reach
// the coarsest step), and so needs more hypotheses.
void expect_finer(const HypothesisSpacing& finer, const HypothesisSpacing& coarser) {
  ASSERT_EQ(finer.at, coarser.at);
  int told = 0;
  for (std::size_t i = 0; i < finer.at.size(); ++i) {
    EXPECT_LE(finer.step[i], coarser.step[i]) << "d* " << finer.at[i];
    if (coarser.resolvable[i] < coarser.max_step) {
      EXPECT_LT(finer.resolvable[i], coarser.resolvable[i]) << "d* " << finer.at[i];
      ++told;
    } else {
      EXPECT_LE(finer.resolvable[i], coarser.resolvable[i]) << "d* " << finer.at[i];
    }
  }
  EXPECT_GE(told, static_cast<int>(finer.at.size()) / 2);  // not only at the bounds
  EXPECT_GT(finer.values.size(), coarser.values.size());
}

TEST(PairSpacing, LowerNoiseGivesAFinerSpacing) {
  const BankPair p;
  const HypothesisSpacing low =
      choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), p.settings(1, 15, 0.01), {});
  const HypothesisSpacing high =
      choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), p.settings(1, 15, 0.04), {});
  expect_finer(low, high);
  // the values cover the range, ascending, each step within the bounds
  for (const HypothesisSpacing* h : {&low, &high}) {
    EXPECT_DOUBLE_EQ(h->values.front(), 1.0);
    EXPECT_DOUBLE_EQ(h->values.back(), 15.0);
    for (std::size_t i = 1; i < h->values.size(); ++i) {
      EXPECT_GT(h->values[i] - h->values[i - 1], 0.25 * h->min_step - 1e-9);
      EXPECT_LE(h->values[i] - h->values[i - 1], h->max_step + 1e-9);
    }
  }
  // Below 1–3 px the two patterns' PSFs are too small to differ: not resolvable within 2 px.
  EXPECT_DOUBLE_EQ(low.resolvable.front(), kMaxAutoStepPx);
}

// Two disks of radius ratio 1.1 are more alike than two of ratio 1.5, and a weaker prior (less
// texture) leaves less to tell blurs by: both flatten the criterion, and both coarsen the steps.
// Two identical apertures at one focus cannot tell blurs apart at all (μ = 0): every step is the
// coarsest allowed.
TEST(PairSpacing, APairWithAFlatterCriterionGetsCoarserSteps) {
  const cv::Mat disk = optics::circular_transmittance(33);
  const cv::Mat small = optics::circular_transmittance(33, 1 / 1.5),
                near = optics::circular_transmittance(33, 1 / 1.1);
  const PairDfdSettings s = range_settings(1, 15, 0.01);
  PairSeparation s15(disk, small, same_focus_blur_map(), 0.01, 0.01, {}, 64);
  PairSeparation s11(disk, near, same_focus_blur_map(), 0.01, 0.01, {}, 64);
  ASSERT_LT(s11.mu(10.0, 9.0), 0.5 * s15.mu(10.0, 9.0));  // the premise: ratio 1.1's is flatter
  expect_finer(choose_hypothesis_spacing(disk, small, same_focus_blur_map(), s, {}),
               choose_hypothesis_spacing(disk, near, same_focus_blur_map(), s, {}));
  const BankPair p;
  NaturalImagePrior weak;
  weak.scale = 1e-4;  // a tenth of the default
  expect_finer(choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), p.settings(1, 15, 0.01), {}),
               choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), p.settings(1, 15, 0.01), weak));
  const HypothesisSpacing same =
      choose_hypothesis_spacing(disk, disk, same_focus_blur_map(), range_settings(3, 15, 0.01), {});
  for (double st : same.step) EXPECT_DOUBLE_EQ(st, kMaxAutoStepPx);
  EXPECT_EQ(same.values.size(), 7u);  // 3, 5, …, 15
}

TEST(PairSpacing, TheBudgetWidensTheStepsButNeverBeyondTheCoarsest) {
  const CodedPairPatterns p;
  PairDfdSettings s = range_settings(1, 15, 0.002);
  const HypothesisSpacing free = choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), s, {});
  ASSERT_GT(free.values.size(), 12u);
  s.max_hypotheses = 12;
  const HypothesisSpacing capped = choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), s, {});
  EXPECT_LE(capped.values.size(), 12u);
  EXPECT_GT(capped.widened, 1.0);
  s.max_hypotheses = 3;  // 15 px cannot be covered in 3 values 2 px apart: 2 px it is
  const HypothesisSpacing floor = choose_hypothesis_spacing(p.a, p.b, same_focus_blur_map(), s, {});
  EXPECT_EQ(floor.values.size(), 8u);
  for (double st : floor.step) EXPECT_LE(st, kMaxAutoStepPx + 1e-12);
}

// The refinement fits its cubic at whatever positions the hypotheses have: an exact cubic sampled
// unevenly gives its exact minimum.
TEST(PairSpacing, CubicRefinementHandlesUnevenSpacing) {
  const double x[5] = {4.0, 4.6, 5.5, 6.1, 7.9};
  double w[5];
  for (int i = 0; i < 5; ++i) w[i] = (x[i] - 5.83) * (x[i] - 5.83) * (x[i] + 3.0);
  EXPECT_NEAR(cubic_minimum(x, w, 5, 4.6, 6.1), 5.83, 1e-6);
  const CubicFit fit(x, 5);
  EXPECT_NEAR(fit.minimum(w, 4.6, 6.1), 5.83, 1e-6);
}

// A staircase of fronto-parallel steps through the coded pair: with "auto" the run searches the
// spacing the pair resolves and stays as accurate as the fixed 1 px step (median absolute error
// within 0.1 px of it, the ±1 px share within 3 points). The test can fail both ways: a spacing
// too coarse loses the steps' sub-pixel blur, one too fine or misplaced the ±1 px share.
TEST(PairSpacing, AutoStepIsAsAccurateAsTheFixedStepOnAStaircase) {
  const int rows = 96, cols = 192;
  const cv::Mat sharp = psfcam::testing::octave_texture(rows, cols, 11);
  const CodedPairPatterns p;
  const double steps[4] = {3.3, 6.6, 9.2, 12.7};
  cv::Mat ia(rows, cols, CV_32FC1), ib(rows, cols, CV_32FC1), truth(rows, cols, CV_32FC1);
  for (int k = 0; k < 4; ++k) {
    const cv::Mat a = psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.a, steps[k]), 0.004, 20 + k);
    const cv::Mat b = psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.b, steps[k]), 0.004, 30 + k);
    const cv::Rect band(k * cols / 4, 0, cols / 4, rows);
    a(band).copyTo(ia(band));
    b(band).copyTo(ib(band));
    truth(band).setTo(steps[k]);
  }
  auto score = [&](bool auto_step, std::size_t* count) {
    PairDfdSettings s = range_settings(1, 15, 0.004);
    s.register_pair = false;
    s.auto_step = auto_step;
    const PairDfdResult r = pair_dfd(ia, ib, p.a, p.b, same_focus_blur_map(), s);
    *count = r.coarse.size();
    std::vector<double> err;
    for (int y = 12; y < rows - 12; ++y)
      for (int x = 0; x < cols; ++x) {
        const int k = x / (cols / 4);
        if (x - k * cols / 4 < 12 || (k + 1) * cols / 4 - x < 12) continue;  // away from the edges
        err.push_back(std::abs(r.value.at<float>(y, x) - truth.at<float>(y, x)));
      }
    std::nth_element(err.begin(), err.begin() + err.size() / 2, err.end());
    const double within = std::count_if(err.begin(), err.end(), [](double e) { return e <= 1.0; });
    return std::make_pair(err[err.size() / 2], within / err.size());
  };
  std::size_t n_fixed = 0, n_auto = 0;
  const auto [mae_fixed, within_fixed] = score(false, &n_fixed);
  const auto [mae_auto, within_auto] = score(true, &n_auto);
  EXPECT_EQ(n_fixed, 15u);
  EXPECT_NE(n_auto, n_fixed);  // the spacing did change
  EXPECT_LT(mae_auto, mae_fixed + 0.1);
  EXPECT_GT(within_auto, within_fixed - 0.03);
  EXPECT_GT(within_fixed, 0.8);  // the premise: the fixed step does well here
}

// coarse_step_px takes "auto" or a number of px; anything else is refused naming the field, and
// the report's model_order names the spacing decision with its measured criterion.
TEST(PairSpacing, TheSessionReadsAutoAndReportsTheSpacingDecision) {
  const CodedPairPatterns p;
  const cv::Mat sharp = psfcam::testing::octave_texture(64, 64, 3);
  const CodedInput a{psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.a, 5.0), 0.005, 1), p.a, "A"};
  const CodedInput b{psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.b, 5.0), 0.005, 2), p.b, "B"};
  const auto dir = std::filesystem::temp_directory_path() / "psfcam-pair-spacing-test";
  CodedRunContext ctx;
  ctx.params = {{"blur_range", "2:9"}, {"register", false}};
  for (const nlohmann::json& bad : {nlohmann::json("fine"), nlohmann::json(0.01), nlohmann::json::array()}) {
    ctx.params["coarse_step_px"] = bad;
    try {
      run_coded_pair(a, b, ctx, dir);
      ADD_FAILURE() << "took coarse_step_px " << bad.dump();
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "params.coarse_step_px") << bad.dump();
      EXPECT_NE(std::string(e.what()).find("auto"), std::string::npos) << e.what();
    }
  }
  // The default the user gets: the fixed 1 px step (auto lost on one suite scene, docs/methods.md).
  ctx.params.erase("coarse_step_px");
  const nlohmann::json defaults = run_coded_pair(a, b, ctx, dir);
  EXPECT_DOUBLE_EQ(defaults.at("dfd").at("hypotheses").at("coarse_step").get<double>(), 1.0);
  EXPECT_EQ(defaults.at("dfd").at("hypotheses").at("coarse"), 8);  // 2, 3, …, 9
  EXPECT_FALSE(defaults.at("dfd").at("hypotheses").contains("spacing"));
  ctx.params["coarse_step_px"] = "auto";
  const nlohmann::json report = run_coded_pair(a, b, ctx, dir);
  const nlohmann::json* decision = nullptr;
  for (const auto& d : report.at("model_order"))
    if (d.at("decision") == "hypotheses") decision = &d;
  ASSERT_NE(decision, nullptr);
  const nlohmann::json& spacing = decision->at("measured").at("spacing");
  EXPECT_EQ(decision->at("measured").at("coarse_step_px"), "auto");
  EXPECT_DOUBLE_EQ(spacing.at("z").get<double>(), kSpacingZ);
  EXPECT_GT(spacing.at("mu_threshold").get<double>(), 0.0);
  EXPECT_EQ(spacing.at("d_star_px").size(), spacing.at("resolvable_step_px").size());
  EXPECT_EQ(spacing.at("count"), report.at("dfd").at("hypotheses").at("coarse"));
  EXPECT_EQ(decision->at("chosen"), report.at("hypotheses").size());
  ctx.params["coarse_step_px"] = "1.5";  // numeric text stays a fixed step
  const nlohmann::json fixed = run_coded_pair(a, b, ctx, dir);
  EXPECT_DOUBLE_EQ(fixed.at("dfd").at("hypotheses").at("coarse_step").get<double>(), 1.5);
  EXPECT_FALSE(fixed.at("dfd").at("hypotheses").contains("spacing"));
  std::filesystem::remove_all(dir);
}

// The fine pass cuts each gap of the uneven auto grid into equal parts of about fine_step, so no
// value lands a sliver from a coarse one (adding fine_step multiples to a 0.7 px gap would leave
// 0.2 px; the cubic through such uneven neighbours lost 0.1 of the ±1 px share on a suite scene).
TEST(PairSpacing, TheFinePassKeepsTheUnevenGridLocallyEven) {
  const CodedPairPatterns p;
  const cv::Mat sharp = psfcam::testing::octave_texture(96, 96, 5);
  const double sigma = 0.004;
  const cv::Mat ia = psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.a, 11.0), sigma, 6);
  const cv::Mat ib = psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.b, 11.0), sigma, 7);
  PairDfdSettings s = range_settings(1, 15, sigma);
  s.register_pair = false;
  s.auto_step = true;
  s.fit_prior = true;  // the fitted prior: steps of 0.5–0.7 px above 10 px here
  const PairDfdResult r = pair_dfd(ia, ib, p.a, p.b, same_focus_blur_map(), s);
  // the premise: gaps that are not multiples of fine_step, and a fine pass that added values
  bool uneven = false;
  for (std::size_t i = 1; i < r.coarse.size(); ++i) {
    const double parts = (r.coarse[i] - r.coarse[i - 1]) / s.fine_step;
    uneven |= std::abs(parts - std::round(parts)) > 0.2;
  }
  ASSERT_TRUE(uneven);
  ASSERT_GT(r.hypotheses.size(), r.coarse.size());
  auto coarse = [&](double v) { return std::binary_search(r.coarse.begin(), r.coarse.end(), v); };
  for (std::size_t i = 1; i < r.hypotheses.size(); ++i)
    if (!coarse(r.hypotheses[i]) || !coarse(r.hypotheses[i - 1])) {
      EXPECT_GT(r.hypotheses[i] - r.hypotheses[i - 1], 0.6 * s.fine_step) << r.hypotheses[i];
    }
  EXPECT_NEAR(psfcam::testing::median_inner(r.value, 12), 11.0, 0.5);
}

// The threshold's statistics against W itself: a plane at d* = 8 px, W(d) − W(d*) read at the
// centres of windows one window apart (independent), in units of σ. Its spread over the windows
// is what the rule assumes, √(μ/N), to within 0.5–1.2× (measured 0.75–0.81×: the residual's noise
// is a little below unit variance once the Wiener fit has absorbed some), so the pixels of a
// window are not so correlated that N misleads. Its mean is not: the rise M predicts,
// μ/√(2π), is larger than the measured one at every offset, and at +0.1 and +0.2 px the wrong
// hypothesis's W is on average even lower (M leaves out the part of the residual energy that
// depends on the hypothesis whatever the truth, which favours one side). That bias, not the noise,
// bounds what
// finer steps can buy.
TEST(PairSpacing, TheWindowsSpreadIsTheRulesAndItsRiseIsBelowThePredictedOne) {
  const CodedPairPatterns p;
  const int side = 336;
  const cv::Mat sharp = psfcam::testing::octave_texture(side, side, 9);
  const double sigma = 0.004, d_star = 8.0;
  const cv::Mat ia = psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.a, d_star), sigma, 10);
  const cv::Mat ib = psfcam::testing::convolve_with_noise(sharp, pattern_psf(p.b, d_star), sigma, 11);
  const PairDfdSettings s = range_settings(1, 15, sigma);  // the fixed prior, as PairSeparation's
  const std::vector<double> vals = {d_star, d_star - 0.2, d_star + 0.2, d_star + 0.4};
  const std::vector<cv::Mat> w = residual_maps(ia, ib, p.a, p.b, same_focus_blur_map(), s, vals);
  PairSeparation sep(p.a, p.b, same_focus_blur_map(), sigma, sigma, s.prior, 64);
  const int n = s.window_px;
  for (std::size_t k = 1; k < vals.size(); ++k) {
    std::vector<double> dw;
    for (int y = n; y + n < side; y += n)
      for (int x = n; x + n < side; x += n)
        dw.push_back((w[k].at<float>(y, x) - w[0].at<float>(y, x)) / sigma);
    double mean = 0, var = 0;
    for (double d : dw) mean += d;
    mean /= static_cast<double>(dw.size());
    for (double d : dw) var += (d - mean) * (d - mean);
    var /= static_cast<double>(dw.size() - 1);
    const double mu = sep.mu(vals[k], d_star);
    const double spread = std::sqrt(var) / std::sqrt(mu / (n * n));
    EXPECT_GT(spread, 0.5) << "d " << vals[k];
    EXPECT_LT(spread, 1.2) << "d " << vals[k];
    EXPECT_LT(mean, 0.5 * mu / std::sqrt(2.0 * std::numbers::pi)) << "d " << vals[k];
  }
}
