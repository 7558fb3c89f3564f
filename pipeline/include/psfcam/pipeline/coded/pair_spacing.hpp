#pragma once
// The spacing of a coded pair's depth hypotheses chosen from the pair's own criterion
// (`coarse_step_px: "auto"`, docs/methods.md §3).
//
// μ(d, d*) = mean_ξ A·|K1ᵈK2^{d*} − K2ᵈK1^{d*}|² / (σ2²|K1ᵈ|² + σ1²|K2ᵈ|² + σ1²σ2²/A) is eq 4.8's
// M(K1, K2, d, d*) squared and divided by σ² (M = σ·√μ in PairCriterion): the expected rise, per
// pixel, of the noise-normalised residual energy Σ_i |r_i|²/σ_i² when hypothesis d is taken for
// the true blur d*, with σ_i the run's per-image noise and A the run's prior. It is dimensionless
// (noise variances per pixel).
//
// W sums |r_i|/σ_i over the window's N = window_px² pixels. For a small mismatch s (in noise std)
// on top of unit noise n, E|n + s| − E|n| ≈ s²/√(2π) and Var(|n + s| − |n|) ≈ s², so over the
// window W(d) − W(d*) has mean N·μ/√(2π) and standard deviation √(N·μ): its signal-to-noise ratio
// is √(N·μ/(2π)). Hypothesis d is told from d* when that ratio reaches z = kSpacingZ (2: the
// wrong hypothesis's W lies above the true one's in 97.7 % of windows), i.e. μ ≥ 2π·z²/N. The
// pixels of a window are not independent (the residual is correlated over a few pixels), so N
// overstates the samples and the rule errs towards finer steps.

#include <map>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"

namespace psfcam::pipeline::coded {

constexpr double kSpacingZ = 2.0;
// The coarsest automatic step: the nearest hypothesis is then within ±1 px of any blur, so a
// pixel can be right within ±1 px before any refinement.
constexpr double kMaxAutoStepPx = 2.0;

// μ(d, d*) for one pair at one noise level and prior, on a grid × grid frequency grid (the
// patterns' PSFs must fit: grid ≥ the largest kernel). OTFs are cached by blur value.
class PairSeparation {
 public:
  PairSeparation(const cv::Mat& pattern1, const cv::Mat& pattern2, const BlurMap& blur_of, double sigma1,
                 double sigma2, const NaturalImagePrior& prior, int grid);
  double mu(double d, double d_star);
  int evaluations() const { return evaluations_; }
  int grid() const { return grid_; }

 private:
  const cv::Mat& otf(int image, double blur);
  cv::Mat t1_, t2_;
  BlurMap blur_of_;
  double s1_, s2_;
  int grid_;
  DirectOtf direct_;
  cv::Mat inv_a_, weights_;
  std::map<double, cv::Mat> cache_[2];  // by value (stable references)
  int evaluations_ = 0;
};

// The frequency grid PairSeparation needs for blurs up to `largest_blur_px`: 64, or the next power
// of two holding twice the kernel, at most 512.
int separation_grid(double largest_blur_px);

struct HypothesisSpacing {
  double z = kSpacingZ;
  int window_samples = 0;   // N = window_px²
  double mu_threshold = 0;  // 2π·z²/N
  double min_step = 0, max_step = 0;
  std::vector<double> at;          // sampled d*
  std::vector<double> resolvable;  // δ(d*) where both d* ± δ reach the threshold (px, unclamped; max_step
                                   // where none up to it does)
  std::vector<double> step;        // δ clamped to [min_step, max_step] (and widened for the budget)
  std::vector<double> values;      // the coarse hypotheses, ascending
  double widened = 1.0;            // factor applied to the steps to keep within max_hypotheses
  int evaluations = 0;             // μ evaluations
  int grid = 0;
  double seconds = 0;
  nlohmann::json to_json() const;
};

// δ(d*) at d* sampled every ≈ 2 px across [value_min, value_max] (at least 2 samples, at most 17):
// the smallest δ in [fine_step, kMaxAutoStepPx] at which μ(d* − δ, d*) and μ(d* + δ, d*) both reach
// the threshold, searched on 9 geometric steps and interpolated as μ ∝ δ² between the last short
// and the first long enough. The coarse hypotheses then walk the range from value_min, each step the
// δ interpolated at the current value; if they exceed max_hypotheses every step is widened by one
// factor (still at most kMaxAutoStepPx) until they fit. `prior` is the run's (fitted or fixed).
HypothesisSpacing choose_hypothesis_spacing(const cv::Mat& pattern1, const cv::Mat& pattern2,
                                            const BlurMap& blur_of, const PairDfdSettings& s,
                                            const NaturalImagePrior& prior);

}  // namespace psfcam::pipeline::coded
