#include "psfcam/pipeline/coded/criterion.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <iostream>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/optics/psf.hpp"

using namespace psfcam::pipeline::coded;
namespace optics = psfcam::optics;

namespace {

// Radius ratio with the largest pair score R among `ratios`: the large disk fills the frame, the
// small one has radius 1/ratio of it; both patterns share one 65×65 grid so their PSFs are
// area-sampled at the same blur size.
double best_circular_ratio(NoiseModel noise, const std::vector<double>& ratios,
                           std::vector<double>* scores = nullptr) {
  PairSettings s;  // d* = 15 px, σ = 0.005, A ∝ |ξ|^-2 (docs/methods.md §3)
  s.noise = noise;
  s.grid = 128;
  PairCriterion crit(s);
  const cv::Mat large = optics::circular_transmittance(65, 1.0);
  double best = 0, best_ratio = 0;
  for (double r : ratios) {
    const double score = crit.score(large, optics::circular_transmittance(65, 1.0 / r));
    if (scores) scores->push_back(score);
    std::cout << "ratio " << r << " R " << score << "\n";
    if (score > best) best = score, best_ratio = r;
  }
  return best_ratio;
}

std::vector<double> ratio_range(double lo, double hi) {
  std::vector<double> out;
  for (double r = lo; r <= hi + 1e-9; r += 0.1) out.push_back(r);
  return out;
}

}  // namespace

TEST(ApertureCriterion, DeltaPsfErrorIsNoiseVariance) {
  // A PSF much smaller than a pixel has |K| = 1: R = mean σ²/(1 + σ²/A) ≈ σ² (to 1 %: σ²/A ≤
  // 2.5e-5·0.5²/1e-3 ≈ 0.6 % at the highest frequency).
  CriterionSettings s;
  s.sigma = 0.005;
  s.blur_px = 0.0;
  ApertureCriterion crit(s);
  const double r = crit.deblur_error(optics::circular_transmittance(13));
  EXPECT_NEAR(r, s.sigma * s.sigma, 0.01 * s.sigma * s.sigma);
}

TEST(ApertureCriterion, LargerBlurGivesLargerError) {
  CriterionSettings s;
  ApertureCriterion crit(s);
  const cv::Mat disk = optics::circular_transmittance(33);
  s.blur_px = 8;
  ApertureCriterion small(s);
  EXPECT_GT(crit.deblur_error(disk), small.deblur_error(disk));
}

TEST(ApertureCriterion, ShotNoiseModelPenalisesDarkPatterns) {
  // A small disk is a smaller blur but passes 1/4 of the light: under the shot model its noise
  // doubles, under same_sigma it does not; the two models must rank it differently vs its size.
  CriterionSettings s;
  s.noise = NoiseModel::kShot;
  ApertureCriterion shot(s);
  s.noise = NoiseModel::kSameSigma;
  ApertureCriterion same(s);
  const cv::Mat half = optics::circular_transmittance(33, 0.5);
  EXPECT_GT(shot.deblur_error(half), same.deblur_error(half) * 1.1);
}

TEST(PairCriterion, CircularPairPeaksNearRatioOnePointFiveWithShotNoise) {
  // Shot-noise weighting (each image by its own light), R sampled every 0.05 over 1.1–2.6.
  // Within the thesis's plotted range 1.1–2.0 the best ratio lies in 1.35–1.5 (thesis: 1.5;
  // measured 1.4 here, 1.35–1.4 with analytic disk OTFs; R(1.5) within 1 % of it).
  std::vector<double> ratios, scores;
  for (int i = 0; i <= 30; ++i) ratios.push_back(1.1 + 0.05 * i);
  best_circular_ratio(NoiseModel::kShot, ratios, &scores);
  auto argmax_in = [&](double lo, double hi, bool largest) {
    std::size_t best = 0;
    bool found = false;
    for (std::size_t i = 0; i < ratios.size(); ++i) {
      if (ratios[i] < lo - 1e-9 || ratios[i] > hi + 1e-9) continue;
      if (!found || (largest ? scores[i] > scores[best] : scores[i] < scores[best])) best = i, found = true;
    }
    return best;
  };
  const std::size_t first = argmax_in(1.1, 2.0, true);
  EXPECT_GE(ratios[first], 1.35 - 1e-9);
  EXPECT_LE(ratios[first], 1.5 + 1e-9);
  EXPECT_GT(scores[8], 0.99 * scores[first]);  // ratios[8] = 1.5
  // Past 2 the curve rises again: R dips where the small disk's first OTF zero meets the large
  // disk's second (the jinc zeros j₁,₁ = 3.832 and j₁,₂ = 7.016 give the ratio 1.831), and a second
  // maximum follows between that and the next coincidence (j₁,₃/j₁,₁ = 2.655). The dip must sit at
  // 1.83 ± 0.05 (the sampling step) ...
  const std::size_t dip = argmax_in(1.6, 2.1, false);
  EXPECT_NEAR(ratios[dip], 1.831, 0.05 + 1e-9);
  EXPECT_LT(scores[dip], 0.95 * scores[first]);
  // ... and the second maximum (measured at 2.2) is as high as the first to within 1 % (an
  // analytic continuous-disk computation puts them within 0.05 %: a near tie that the pattern
  // grid decides — 65 cells favour 1.4 by 0.35 %, the CLI's 33 cells favour 2.2 by 0.8 %).
  const std::size_t second = argmax_in(2.0, 2.6, true);
  EXPECT_GT(ratios[second], 2.05);
  EXPECT_LT(ratios[second], 2.5);
  EXPECT_NEAR(scores[second] / scores[first], 1.0, 0.01);
}

TEST(PairCriterion, SameSigmaForBothImagesFavoursLargeRatios) {
  // docs/methods.md §3: with one σ for both images R rises again past ratio 2 — ignoring that the small
  // aperture collects less light rewards ever smaller apertures.
  std::vector<double> scores;
  const double best = best_circular_ratio(NoiseModel::kSameSigma, ratio_range(1.1, 3.0), &scores);
  EXPECT_GT(best, 2.0);
}

TEST(PairCriterion, AnalyticGaussianPairPeaksBetweenOnePointSixAndTwo) {
  // Analytic Gaussian OTFs (no frame, no pixel sampling), read-noise model (σ2 ∝ ratio²: light ∝
  // 1/ratio²), the large aperture passing the whole frame's light: the optimum is at 1.8–1.9 with
  // these settings (it moves down as the images get noisier: the gridded test below passes 14 %
  // of the light and peaks at 1.75). Accept 1.6–2.0.
  PairSettings s;
  s.noise = NoiseModel::kRead;
  s.grid = 128;
  PairCriterion crit(s);
  double best = 0, best_ratio = 0;
  for (double r : ratio_range(1.1, 3.0)) {
    const double score = crit.gaussian_curve(15.0 / 4.0, r, 1.0, 1.0 / (r * r)).score;
    if (score > best) best = score, best_ratio = r;
  }
  EXPECT_GE(best_ratio, 1.6 - 1e-9);
  EXPECT_LE(best_ratio, 2.0 + 1e-9);
}

TEST(PairCriterion, GaussianPairPeaksNearOnePointSevenUnderReadNoise) {
  // Thesis §4.3 / Rajagopalan & Chaudhuri: Gaussian pairs are best at a width ratio ≈ 1.7 (1.73).
  // Gridded apertures (optics::gaussian_transmittance, 65×65 cells); the large one has w = 0.3 of
  // the half frame, so the frame edge lies 3.3 w out, truncation removes 0.2 % of the light and
  // the PSFs are Gaussian. Read-noise weighting (signal ∝ light, noise fixed: σ2 = σ1·ratio²)
  // reproduces the optimum: measured 1.75 (R(1.8) within 0.02 %; 1.70 on the CLI's 33-cell grid).
  // The top is flat (R within 1.1 % of the best over 1.65–1.9), hence ±0.1 around 1.7 for the
  // sampled argmax.
  PairSettings s;  // d* = 15 px, σ = 0.005, A ∝ |ξ|^-2
  s.noise = NoiseModel::kRead;
  s.grid = 128;
  PairCriterion read(s);
  const cv::Mat large = optics::gaussian_transmittance(65, 0.3);
  auto small = [](double ratio) { return optics::gaussian_transmittance(65, 0.3 / ratio); };
  double best = 0, best_ratio = 0;
  for (int i = 0; i <= 16; ++i) {
    const double r = 1.4 + 0.05 * i;
    const double score = read.score(large, small(r));
    std::cout << "gaussian read ratio " << r << " R " << score << "\n";
    if (score > best) best = score, best_ratio = r;
  }
  EXPECT_GE(best_ratio, 1.6 - 1e-9);
  EXPECT_LE(best_ratio, 1.8 + 1e-9);
  // The maximum is inside the scanned 1.4–2.2, not at its ends.
  EXPECT_GT(best, 1.02 * read.score(large, small(1.4)));
  EXPECT_GT(best, 1.02 * read.score(large, small(2.2)));
  // Shot noise (σ2 = σ1·ratio) does not reproduce it: its optimum is at 2.65 (measured), and
  // R(2.6) exceeds R(1.75) by 13 %; require 5 %.
  s.noise = NoiseModel::kShot;
  PairCriterion shot(s);
  EXPECT_GT(shot.score(large, small(2.6)), 1.05 * shot.score(large, small(1.75)));
}

TEST(PairCriterion, IdenticalPatternsCannotTellDepth) {
  // Two equal apertures give D = 0 at every hypothesis: R = 0.
  PairCriterion crit(PairSettings{});
  const cv::Mat disk = optics::circular_transmittance(33);
  EXPECT_NEAR(crit.score(disk, disk), 0.0, 1e-9);
}

TEST(AreaSampling, FastEvaluatorWeightsMatchOpticsAperturePsf) {
  // The evaluators build PSFs as W·P·Wᵀ; they must equal optics::aperture_psf (same area sampling,
  // same 180° rotation behind the focal plane) to float precision.
  const cv::Mat t = optics::levin2007_transmittance();
  for (double b : {9.3, -9.3, 4.0}) {
    cv::Mat w, p64;
    area_sampling_weights(t.rows, b).convertTo(w, CV_64FC1);
    t.convertTo(p64, CV_64FC1);
    cv::Mat mine = w * p64 * w.t();
    mine /= cv::sum(mine)[0];
    const cv::Mat theirs = psfcam::optics::aperture_psf(t, b);
    ASSERT_EQ(mine.rows, theirs.rows) << b;
    cv::Mat theirs64;
    theirs.convertTo(theirs64, CV_64FC1);
    EXPECT_LT(cv::norm(mine, theirs64, cv::NORM_INF), 1e-6) << b;
  }
}
