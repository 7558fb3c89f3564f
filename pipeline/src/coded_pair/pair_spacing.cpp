#include "psfcam/pipeline/coded/pair_spacing.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <numbers>

#include "psfcam/pipeline/coded/criterion.hpp"

namespace psfcam::pipeline::coded {

int separation_grid(double largest_blur_px) {
  const int kernel = static_cast<int>(std::ceil(std::abs(largest_blur_px))) + 3;
  int grid = 64;
  while (grid < 2 * kernel && grid < 512) grid *= 2;
  return grid;
}

PairSeparation::PairSeparation(const cv::Mat& pattern1, const cv::Mat& pattern2, const BlurMap& blur_of,
                               double sigma1, double sigma2, const NaturalImagePrior& prior, int grid)
    : t1_(pattern1),
      t2_(pattern2),
      blur_of_(blur_of),
      s1_(sigma1),
      s2_(sigma2),
      grid_(grid),
      direct_(grid, grid),
      inv_a_(inverse_prior(grid, grid, prior)),
      weights_(half_spectrum_weights(grid, grid)) {}

// The OTF of image `image` (0 or 1) at hypothesis value v (unit-sum PSF, plain DFT), cached.
const cv::Mat& PairSeparation::otf(int image, double v) {
  auto& cache = cache_[image];
  if (const auto it = cache.find(v); it != cache.end()) return it->second;
  const auto [b1, b2] = blur_of_(v);
  cv::Mat psf = pattern_psf(image == 0 ? t1_ : t2_, image == 0 ? b1 : b2);
  if (psf.rows > grid_) {  // a kernel wider than the grid: keep its centre (the grid is chosen to hold it)
    const int c = psf.rows / 2, h = (grid_ - 1) / 2;
    psf = psf(cv::Rect(c - h, c - h, 2 * h + 1, 2 * h + 1)).clone();
    psf /= cv::sum(psf)[0];
  }
  return cache.emplace(v, direct_.otf(psf)).first->second;
}

double PairSeparation::mu(double d, double d_star) {
  ++evaluations_;
  // μ = (M/σ)²: eq 4.8's M at σ = 1
  const double m =
      pair_m(otf(0, d), otf(1, d), otf(0, d_star), otf(1, d_star), inv_a_, weights_, s1_, s2_, 1.0);
  return m * m;
}

namespace {

// The smallest δ in [lo, hi] at which both sides reach `threshold`: 9 geometric steps, then μ ∝ δ²
// between the last short step and the first long enough. Below lo (lo already enough) it is
// extrapolated the same way; hi when no step up to hi is enough.
double resolvable_step(PairSeparation& sep, double d_star, double lo, double hi, double threshold) {
  auto both = [&](double delta) {
    return std::min(sep.mu(d_star - delta, d_star), sep.mu(d_star + delta, d_star));
  };
  constexpr int kSteps = 9;
  double prev_delta = 0, prev_mu = 0;
  for (int k = 0; k < kSteps; ++k) {
    const double delta = lo * std::pow(hi / lo, k / double(kSteps - 1));
    const double m = both(delta);
    if (m >= threshold) {
      if (k == 0) return m > 0 ? delta * std::sqrt(threshold / m) : delta;
      // log-log interpolation between (prev_delta, prev_mu) and (delta, m)
      if (!(prev_mu > 0)) return delta;
      const double slope = std::log(m / prev_mu) / std::log(delta / prev_delta);
      if (!(slope > 0)) return delta;
      return prev_delta * std::pow(threshold / prev_mu, 1.0 / slope);
    }
    prev_delta = delta, prev_mu = m;
  }
  return hi;
}

// δ at v by linear interpolation between the sampled d*.
double step_at(const HypothesisSpacing& h, double v) {
  if (h.at.size() == 1 || v <= h.at.front()) return h.step.front();
  if (v >= h.at.back()) return h.step.back();
  const auto it = std::upper_bound(h.at.begin(), h.at.end(), v);
  const std::size_t i = static_cast<std::size_t>(it - h.at.begin());
  const double f = (v - h.at[i - 1]) / (h.at[i] - h.at[i - 1]);
  return h.step[i - 1] + f * (h.step[i] - h.step[i - 1]);
}

// value_min, then each value the step at the last one further on, and value_max itself (the last
// walked value moved onto it when it is closer than a quarter step).
std::vector<double> walk_range(const HypothesisSpacing& h, double lo, double hi, double widen,
                               double max_step) {
  std::vector<double> v{lo};
  while (v.back() < hi - 1e-9) {
    const double step = std::min(max_step, widen * step_at(h, v.back()));
    v.push_back(std::min(hi, v.back() + step));
  }
  if (v.size() >= 3 && v.back() - v[v.size() - 2] < 0.25 * step_at(h, v[v.size() - 2])) {
    v.pop_back();
    v.back() = hi;
  }
  return v;
}

}  // namespace

HypothesisSpacing choose_hypothesis_spacing(const cv::Mat& pattern1, const cv::Mat& pattern2,
                                            const BlurMap& blur_of, const PairDfdSettings& s,
                                            const NaturalImagePrior& prior) {
  const auto t0 = std::chrono::steady_clock::now();
  HypothesisSpacing h;
  h.window_samples = s.window_px * s.window_px;
  h.mu_threshold = 2.0 * std::numbers::pi * h.z * h.z / h.window_samples;
  h.min_step = s.fine_step;
  h.max_step = std::max(s.fine_step, kMaxAutoStepPx);
  double largest = 0;
  for (double v : {s.value_min - h.max_step, s.value_max + h.max_step}) {
    const auto [a, b] = blur_of(v);
    largest = std::max({largest, std::abs(a), std::abs(b)});
  }
  PairSeparation sep(pattern1, pattern2, blur_of, s.sigma1, s.sigma2, prior, separation_grid(largest));
  const double range = s.value_max - s.value_min;
  const int samples = std::clamp(static_cast<int>(std::ceil(range / 2.0)) + 1, 2, 17);
  for (int i = 0; i < samples; ++i) {
    const double d_star = range > 0 ? s.value_min + range * i / (samples - 1) : s.value_min;
    const double delta = resolvable_step(sep, d_star, h.min_step, h.max_step, h.mu_threshold);
    h.at.push_back(d_star);
    h.resolvable.push_back(delta);
    h.step.push_back(std::clamp(delta, h.min_step, h.max_step));
    if (range <= 0) break;
  }
  h.values = walk_range(h, s.value_min, s.value_max, 1.0, h.max_step);
  // more values than the budget: widen every step by one factor (never beyond max_step)
  const double finest = *std::min_element(h.step.begin(), h.step.end());
  while (static_cast<int>(h.values.size()) > s.max_hypotheses && h.widened * finest < h.max_step) {
    h.widened *= 1.1;
    h.values = walk_range(h, s.value_min, s.value_max, h.widened, h.max_step);
  }
  if (h.widened > 1.0)
    for (double& st : h.step) st = std::min(h.max_step, st * h.widened);
  h.evaluations = sep.evaluations();
  h.grid = sep.grid();
  h.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return h;
}

nlohmann::json HypothesisSpacing::to_json() const {
  return {{"rule",
           "the step δ(d*) at which both d* ± δ raise W over the window above its noise: "
           "sqrt(N·μ/(2π)) ≥ z, μ = (M/σ)² of eq 4.8 at the run's σ1, σ2 and prior"},
          {"z", z},
          {"window_samples", window_samples},
          {"mu_threshold", mu_threshold},
          {"step_bounds_px", {min_step, max_step}},
          {"d_star_px", at},
          {"resolvable_step_px", resolvable},
          {"step_px", step},
          {"widened_for_budget", widened},
          {"count", values.size()},
          {"criterion_evaluations", evaluations},
          {"grid", grid},
          {"seconds", seconds}};
}

}  // namespace psfcam::pipeline::coded
