// The sizes a scene shows (size_range=auto): a coarse pass on the pair reduced 2x over every second
// size, and from its confident pixels the run of the full range's sizes worth searching at full
// resolution, at the full range's step.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

constexpr int kCoarseStride = 2;               // the coarse pass costs every second size
constexpr double kConfidentScore = 0.1;        // a coarse pixel this sure (raw score) counts
constexpr double kMinConfidentFraction = 0.2;  // fewer confident coarse pixels: the full range
constexpr double kMaxAtEndFraction = 0.05;     // more confident choices at an end: the full range
constexpr double kLowPercentile = 0.02;
constexpr double kHighPercentile = 0.98;
constexpr int kOutsideStride = 8;         // one left-out size in eight is still costed
constexpr double kMaxNarrowedCost = 0.8;  // a narrowed search costing more: the full range

// The coarse pass's search: every second size (and the last) of the full range, at half size.
DiffusionSearchParams coarse_params(const std::vector<double>& full, const DiffusionSearchParams& params) {
  DiffusionSearchParams c = params;
  c.sizes_px.clear();
  c.outside_sizes_px.clear();
  c.mean_weights.clear();
  c.open_below = c.open_above = false;
  c.pad_for_size_px = 0.0;
  const int n = static_cast<int>(full.size());
  for (int k = 0; k < n; k += kCoarseStride) c.sizes_px.push_back(full[static_cast<std::size_t>(k)]);
  if ((n - 1) % kCoarseStride != 0) c.sizes_px.push_back(full.back());
  return halved_params(c);
}

struct CoarseFigures {
  double confident_fraction = 0.0;
  double at_end_fraction = 0.0;  // of the confident pixels
  double low_px = 0.0;           // percentiles of the confident pixels' sizes, full-resolution px
  double high_px = 0.0;
};

CoarseFigures coarse_figures(const DiffusionSearchResult& r) {
  CoarseFigures f;
  std::vector<float> sizes;
  int at_end = 0;
  for (int y = 0; y < r.size_px.rows; ++y) {
    const float* s = r.size_px.ptr<float>(y);
    const float* c = r.confidence.ptr<float>(y);
    const uchar* e = r.at_range_end.ptr<uchar>(y);
    for (int x = 0; x < r.size_px.cols; ++x) {
      if (!(c[x] >= kConfidentScore) || !std::isfinite(s[x])) continue;
      sizes.push_back(2.0f * s[x]);
      at_end += e[x] ? 1 : 0;
    }
  }
  f.confident_fraction = static_cast<double>(sizes.size()) / static_cast<double>(r.size_px.total());
  if (sizes.empty()) return f;
  f.at_end_fraction = static_cast<double>(at_end) / static_cast<double>(sizes.size());
  auto q = [&sizes](double p) {
    const auto k = static_cast<std::ptrdiff_t>(p * static_cast<double>(sizes.size() - 1));
    std::nth_element(sizes.begin(), sizes.begin() + k, sizes.end());
    return static_cast<double>(sizes[static_cast<std::size_t>(k)]);
  };
  f.low_px = q(kLowPercentile);
  f.high_px = q(kHighPercentile);
  return f;
}

nlohmann::json sizes_json(const std::vector<double>& s) {
  return {{"first", s.front()}, {"last", s.back()}, {"count", s.size()}};
}

// The run [k_lo, k_hi] of `full` with the left-out sizes still costed; false when it would cost
// nearly as much as the full range.
bool narrow(const std::vector<double>& full, int k_lo, int k_hi, SizeRange& out) {
  const int n = static_cast<int>(full.size());
  out.sizes_px.assign(full.begin() + k_lo, full.begin() + k_hi + 1);
  // every kOutsideStride-th left-out size from the run outwards, and the far ends
  std::vector<int> costed_k;
  for (int k = k_hi + kOutsideStride; k < n - 1; k += kOutsideStride) costed_k.push_back(k);
  if (k_hi < n - 1) costed_k.push_back(n - 1);
  for (int k = k_lo - kOutsideStride; k > 0; k -= kOutsideStride) costed_k.push_back(k);
  if (k_lo > 0) costed_k.push_back(0);
  out.outside_sizes_px.clear();
  for (int k : costed_k) out.outside_sizes_px.push_back(full[static_cast<std::size_t>(k)]);
  // each left-out size's energy, interpolated linearly between its nearest costed neighbours, is
  // a share of theirs: their weights in the full range's mean
  std::vector<double> w(static_cast<std::size_t>(n), 0.0);
  std::vector<bool> known(static_cast<std::size_t>(n), false);
  for (int k = k_lo; k <= k_hi; ++k) known[static_cast<std::size_t>(k)] = true;
  for (int k : costed_k) known[static_cast<std::size_t>(k)] = true;
  for (int k = 0; k < n; ++k) {
    if (known[static_cast<std::size_t>(k)]) {
      w[static_cast<std::size_t>(k)] += 1.0;
      continue;
    }
    int lo = k;
    int hi = k;
    while (!known[static_cast<std::size_t>(lo)]) --lo;  // the far ends are costed: both exist
    while (!known[static_cast<std::size_t>(hi)]) ++hi;
    w[static_cast<std::size_t>(lo)] += static_cast<double>(hi - k) / (hi - lo);
    w[static_cast<std::size_t>(hi)] += static_cast<double>(k - lo) / (hi - lo);
  }
  out.mean_weights.assign(w.begin() + k_lo, w.begin() + k_hi + 1);
  for (int k : costed_k) out.mean_weights.push_back(w[static_cast<std::size_t>(k)]);
  const int m = k_hi - k_lo + 1;
  const int costed = m + static_cast<int>(out.outside_sizes_px.size());
  out.measured["narrowed_sizes_px"] = sizes_json(out.sizes_px);
  out.measured["outside_sizes_costed"] = out.outside_sizes_px.size();
  out.measured["full_resolution_sizes_costed"] = costed;
  if (costed > kMaxNarrowedCost * n) return false;
  out.open_below = k_lo > 0;
  out.open_above = k_hi < n - 1;
  out.narrowed = true;
  return true;
}

SizeRange full_range(const std::vector<double>& full, SizeRange out, std::string why) {
  out.sizes_px = full;
  out.outside_sizes_px.clear();
  out.mean_weights.clear();
  out.open_below = out.open_above = false;
  out.narrowed = false;
  out.criterion = "full range: " + std::move(why);
  return out;
}

}  // namespace

cv::Mat half_size(const cv::Mat& image) {
  const cv::Mat even = image(cv::Rect(0, 0, image.cols & ~1, image.rows & ~1));
  cv::Mat out;
  cv::resize(even, out, cv::Size(even.cols / 2, even.rows / 2), 0.0, 0.0, cv::INTER_AREA);
  return out;
}

DiffusionSearchParams halved_params(const DiffusionSearchParams& params) {
  DiffusionSearchParams c = params;
  for (double& s : c.sizes_px) s *= 0.5;
  for (double& s : c.outside_sizes_px) s *= 0.5;
  c.pad_for_size_px *= 0.5;
  c.window_radius_px = std::max(1, (params.window_radius_px + 1) / 2);
  c.highpass_inner_px = 0.5 * params.highpass_inner_px;
  // 8 px: the search's automatic outer σ (outer_sigma_for in diffusion_search.cpp)
  c.highpass_outer_px = 0.5 * (params.highpass_outer_px > 0.0 ? params.highpass_outer_px : 8.0);
  if (params.noise_sigma >= 0.0) c.noise_sigma = 0.5 * params.noise_sigma;
  return c;
}

SizeRange choose_size_range(const cv::Mat& clear, const cv::Mat& diffused, const std::vector<double>& full,
                            const DiffusionSearchParams& params, const std::string& mode,
                            const std::atomic<bool>* cancel) {
  if (mode != "auto" && mode != "full")
    throw PipelineError("size_range", "expected \"auto\" or \"full\", got \"" + mode.substr(0, 32) + "\"");
  SizeRange out;
  out.measured = {{"size_range", mode}, {"full_sizes_px", sizes_json(full)}};
  const int n = static_cast<int>(full.size());
  if (mode == "full") return full_range(full, out, "size_range=full");
  if (n < kMinSizesToNarrow)
    return full_range(full, out, "fewer than " + std::to_string(kMinSizesToNarrow) + " sizes");
  if (std::min(clear.cols, clear.rows) < 64)
    return full_range(full, out, "the pair is too small for a coarse pass");

  const auto t0 = std::chrono::steady_clock::now();
  const DiffusionSearchParams cp = coarse_params(full, params);
  const DiffusionSearchResult coarse =
      estimate_diffusion_sizes(half_size(clear), half_size(diffused), cp, {}, cancel);
  const CoarseFigures f = coarse_figures(coarse);
  out.measured["coarse"] = {
      {"scale", 0.5},
      {"sizes", cp.sizes_px.size()},
      {"window_radius_px", cp.window_radius_px},
      {"ms", std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count()},
      {"confident_score", kConfidentScore},
      {"confident_fraction", f.confident_fraction},
      {"confident_at_range_end_fraction", f.at_end_fraction},
      {"p02_px", f.low_px},
      {"p98_px", f.high_px},
      {"margin_steps", kSizeRangeMarginSteps}};
  char text[160];
  if (f.confident_fraction < kMinConfidentFraction) {
    std::snprintf(text, sizeof text, "the coarse pass is sure of %.0f %% of the pixels (below %.0f %%)",
                  100.0 * f.confident_fraction, 100.0 * kMinConfidentFraction);
    return full_range(full, out, text);
  }
  if (f.at_end_fraction > kMaxAtEndFraction) {
    std::snprintf(text, sizeof text,
                  "%.0f %% of the coarse pass's confident choices are at an end of the range (above %.0f %%)",
                  100.0 * f.at_end_fraction, 100.0 * kMaxAtEndFraction);
    return full_range(full, out, text);
  }
  const double step = (full.back() - full.front()) / (n - 1);
  const int k_lo = std::clamp(
      static_cast<int>(std::floor((f.low_px - full.front()) / step)) - kSizeRangeMarginSteps, 0, n - 1);
  const int k_hi = std::clamp(
      static_cast<int>(std::ceil((f.high_px - full.front()) / step)) + kSizeRangeMarginSteps, k_lo, n - 1);
  if (!narrow(full, k_lo, k_hi, out)) {
    std::snprintf(text, sizeof text, "the narrowed search would cost more than %.0f %% of the full one",
                  100.0 * kMaxNarrowedCost);
    return full_range(full, out, text);
  }
  std::snprintf(text, sizeof text,
                "narrowed: the coarse pass's confident sizes (p02 %.2f px, p98 %.2f px) widened by %d steps",
                f.low_px, f.high_px, kSizeRangeMarginSteps);
  out.criterion = text;
  return out;
}

}  // namespace psfcam::pipeline::diffusion
