#include "psfcam/pipeline/sweep/edge_refine.hpp"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/dog_baseline.hpp"

namespace psfcam::pipeline::sweep {
namespace {

constexpr int kCandidates = 5;

struct Undecided {
  int x = 0;
  std::array<float, kCandidates> value{};  // NaN: no candidate
  float best_measure = -1.0f;
  float own_measure = -1.0f;  // value[0]'s: the pixel's own index
  float chosen = std::numeric_limits<float>::quiet_NaN();
};

void check_inputs(const std::vector<cv::Mat>& frames, const cv::Mat& index) {
  if (index.type() != CV_32FC1) throw PipelineError("index", "index refinement needs a CV_32F index map");
  if (frames.empty()) throw PipelineError("frames", "index refinement: empty stack");
  for (const auto& f : frames)
    if (f.type() != CV_32FC1 || f.size() != index.size())
      throw PipelineError("frames", "index refinement: every frame must be CV_32F of the index map's size");
}

// Sets each pixel `gather(y, row)` lists (value[0] its own index) to the candidate whose (rounded)
// frame has the largest |DoG| measure (Gaussian window `sigma`) at the pixel, where that measure
// exceeds its own index's by more than `margin`. The measure is computed one frame at a time, per
// stripe, over the rows whose pixels name that frame. Returns {pixels listed, pixels changed}.
template <typename Gather>
std::pair<long, long> choose_sharpest(const std::vector<cv::Mat>& frames, double sigma, float margin,
                                      cv::Mat& index, const Gather& gather) {
  const int rows = index.rows, cols = index.cols, n = static_cast<int>(frames.size());
  const DogParams dog{1.0, 2.0, sigma, 1};
  const int halo = static_cast<int>(std::ceil(4.0 * (dog.sigma_coarse_px + sigma))) + 1;
  std::atomic<long> decided_px{0}, changed_px{0};
  detail::for_each_stripe(rows, 0, [&](const detail::Stripe& st) {
    std::vector<std::vector<Undecided>> undecided(static_cast<std::size_t>(st.end - st.begin));
    // Per frame, the box of the pixels whose candidates name it: its measure is computed there only.
    std::vector<int> first_row(static_cast<std::size_t>(n), rows), last_row(static_cast<std::size_t>(n), -1);
    std::vector<int> first_col(static_cast<std::size_t>(n), cols), last_col(static_cast<std::size_t>(n), -1);
    long decided = 0;
    for (int y = st.begin; y < st.end; ++y) {
      auto& row = undecided[static_cast<std::size_t>(y - st.begin)];
      gather(y, row);
      for (const auto& p : row)
        for (float v : p.value) {
          if (std::isnan(v)) continue;
          const auto f = static_cast<std::size_t>(std::clamp(static_cast<int>(std::lround(v)), 0, n - 1));
          first_row[f] = std::min(first_row[f], y);
          last_row[f] = std::max(last_row[f], y);
          first_col[f] = std::min(first_col[f], p.x);
          last_col[f] = std::max(last_col[f], p.x);
        }
      decided += static_cast<long>(row.size());
    }
    decided_px += decided;
    if (decided == 0) return;
    for (int f = 0; f < n; ++f) {
      const int y0 = first_row[static_cast<std::size_t>(f)], y1 = last_row[static_cast<std::size_t>(f)];
      if (y1 < y0) continue;
      const int read0 = std::max(0, y0 - halo), read1 = std::min(rows, y1 + 1 + halo);
      const int col0 = std::max(0, first_col[static_cast<std::size_t>(f)] - halo);
      const int col1 = std::min(cols, last_col[static_cast<std::size_t>(f)] + 1 + halo);
      const cv::Mat measure = dog_focus_measure(
          frames[static_cast<std::size_t>(f)](cv::Rect(col0, read0, col1 - col0, read1 - read0)), dog);
      for (int y = y0; y <= y1; ++y) {
        const float* m = measure.ptr<float>(y - read0) - col0;
        for (auto& p : undecided[static_cast<std::size_t>(y - st.begin)])
          for (std::size_t c = 0; c < p.value.size(); ++c) {
            const float v = p.value[c];
            if (std::isnan(v) || std::clamp(static_cast<int>(std::lround(v)), 0, n - 1) != f) continue;
            if (c == 0) p.own_measure = m[p.x];
            if (m[p.x] > p.best_measure) {
              p.best_measure = m[p.x];
              p.chosen = v;
            }
          }
      }
    }
    long changed = 0;
    for (int y = st.begin; y < st.end; ++y) {
      float* o = index.ptr<float>(y);
      for (const auto& p : undecided[static_cast<std::size_t>(y - st.begin)]) {
        if (std::isnan(p.chosen) || p.chosen == o[p.x]) continue;
        if (p.own_measure >= 0.0f && !(p.best_measure - p.own_measure > margin)) continue;
        o[p.x] = p.chosen;
        ++changed;
      }
    }
    changed_px += changed;
  });
  return {decided_px.load(), changed_px.load()};
}

}  // namespace

EdgeRefineResult refine_depth_edges(const std::vector<cv::Mat>& frames, const cv::Mat& index,
                                    const EdgeRefineParams& params) {
  StageTimer timer;
  if (params.radius < 0) throw PipelineError("params.edge_refine", "edge_refine must be ≥ 0 px (0 = off)");
  if (!(params.sigma > 0.0))
    throw PipelineError("params.edge_refine_sigma", "edge_refine_sigma must be > 0 px");
  if (!(params.min_range > 0.0))
    throw PipelineError("params.edge_refine_range", "edge_refine_range must be > 0 frames");
  check_inputs(frames, index);

  EdgeRefineResult out;
  out.index = index.clone();
  out.report.stage = "edge_refine";
  out.report.model = {{"rule",
                       "where the index spans > range frames within (2·radius+1)², the candidate index (own, "
                       "±radius px in x and y) whose frame has the largest |DoG| measure at the pixel"},
                      {"radius_px", params.radius},
                      {"sigma_px", params.sigma},
                      {"range_frames", params.min_range}};
  if (params.radius == 0) {
    out.report.model["off"] = true;
    out.report.time_ms = timer.elapsed_ms();
    return out;
  }

  const int rows = index.rows, cols = index.cols;
  const int rad = params.radius;
  // The index's range over the window, NaN left out (±inf where a window has no number).
  cv::Mat finite_mask = index == index;
  cv::Mat lo(index.size(), CV_32F, cv::Scalar(std::numeric_limits<float>::infinity()));
  cv::Mat hi(index.size(), CV_32F, cv::Scalar(-std::numeric_limits<float>::infinity()));
  index.copyTo(lo, finite_mask);
  index.copyTo(hi, finite_mask);
  const cv::Mat window = cv::getStructuringElement(cv::MORPH_RECT, {2 * rad + 1, 2 * rad + 1});
  cv::erode(lo, lo, window, {-1, -1}, 1, cv::BORDER_REPLICATE);
  cv::dilate(hi, hi, window, {-1, -1}, 1, cv::BORDER_REPLICATE);

  const auto [zone, changed] =
      choose_sharpest(frames, params.sigma, 0.0f, out.index, [&](int y, std::vector<Undecided>& row) {
        const float* e = index.ptr<float>(y);
        const float* l = lo.ptr<float>(y);
        const float* h = hi.ptr<float>(y);
        for (int x = 0; x < cols; ++x) {
          if (std::isnan(e[x]) || !(h[x] - l[x] > params.min_range)) continue;
          Undecided p;
          p.x = x;
          p.value = {e[x], index.at<float>(std::max(0, y - rad), x),
                     index.at<float>(std::min(rows - 1, y + rad), x), e[std::max(0, x - rad)],
                     e[std::min(cols - 1, x + rad)]};
          row.push_back(p);
        }
      });
  const double total = static_cast<double>(rows) * cols;
  out.report.metrics["edge_fraction"] = static_cast<double>(zone) / total;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed) / total;
  out.report.time_ms = timer.elapsed_ms();
  return out;
}

double dog_noise_measure_std(double noise_sigma, double sigma) {
  if (!(sigma > 0.0)) throw PipelineError("sigma", "the measure's Gaussian window must be > 0 px");
  // Measured once per σ on white noise of unit std (fixed seed), scaled by noise_sigma: the spread
  // of dog_focus_measure over a textureless patch, which depends on the Gaussian window through the
  // DoG output's correlation length.
  cv::Mat noise(160, 160, CV_32F);
  cv::RNG rng(12345);
  rng.fill(noise, cv::RNG::NORMAL, 0.0, 1.0);
  const cv::Mat m = dog_focus_measure(noise, DogParams{1.0, 2.0, sigma, 1});
  const int b = static_cast<int>(std::ceil(4.0 * (2.0 + sigma))) + 1;
  cv::Scalar mean, std;
  cv::meanStdDev(m(cv::Rect(b, b, 160 - 2 * b, 160 - 2 * b)), mean, std);
  return noise_sigma * std[0];
}

EdgeRefineResult refine_filled(const std::vector<cv::Mat>& frames, const cv::Mat& filled,
                               const cv::Mat& reliable, double sigma, double noise_sigma, double min_z) {
  StageTimer timer;
  if (!(sigma >= 0.0)) throw PipelineError("params.fill_refine", "fill_refine must be ≥ 0 px (0 = off)");
  check_inputs(frames, filled);
  if (reliable.type() != CV_32FC1 || reliable.size() != filled.size())
    throw PipelineError("reliable", "the reliable index must be CV_32F of the filled map's size");
  EdgeRefineResult out;
  out.index = filled.clone();
  out.report.stage = "fill_refine";
  out.report.model = {
      {"rule",
       "each filled pixel takes, of its fill value and the nearest reliable index left, right, above "
       "and below, the one whose frame has the largest |DoG| measure at the pixel"},
      {"sigma_px", sigma}};
  if (sigma == 0.0) {
    out.report.model["off"] = true;
    out.report.time_ms = timer.elapsed_ms();
    return out;
  }
  // On a textureless patch every frame's measure is noise: another candidate wins only by more
  // than `min_z` standard deviations of the difference of two noise measures.
  const double margin =
      noise_sigma > 0.0 ? min_z * std::sqrt(2.0) * dog_noise_measure_std(noise_sigma, sigma) : 0.0;
  out.report.model["measure_margin"] = margin;
  const int rows = filled.rows, cols = filled.cols;
  // The nearest reliable index above and below each pixel (column scans); left and right come from
  // row scans in the gather.
  const float nan = std::numeric_limits<float>::quiet_NaN();
  cv::Mat above(filled.size(), CV_32F, cv::Scalar(nan)), below(filled.size(), CV_32F, cv::Scalar(nan));
  for (int y = 1; y < rows; ++y) {
    const float* r = reliable.ptr<float>(y - 1);
    const float* prev = above.ptr<float>(y - 1);
    float* a = above.ptr<float>(y);
    for (int x = 0; x < cols; ++x) a[x] = std::isnan(r[x]) ? prev[x] : r[x];
  }
  for (int y = rows - 2; y >= 0; --y) {
    const float* r = reliable.ptr<float>(y + 1);
    const float* next = below.ptr<float>(y + 1);
    float* b = below.ptr<float>(y);
    for (int x = 0; x < cols; ++x) b[x] = std::isnan(r[x]) ? next[x] : r[x];
  }
  const auto [holes, changed] = choose_sharpest(
      frames, sigma, static_cast<float>(margin), out.index, [&](int y, std::vector<Undecided>& row) {
        const float* r = reliable.ptr<float>(y);
        const float* f = filled.ptr<float>(y);
        const float* a = above.ptr<float>(y);
        const float* b = below.ptr<float>(y);
        std::vector<float> right(static_cast<std::size_t>(cols), nan);
        for (int x = cols - 2; x >= 0; --x)
          right[static_cast<std::size_t>(x)] =
              std::isnan(r[x + 1]) ? right[static_cast<std::size_t>(x + 1)] : r[x + 1];
        float left = nan;
        for (int x = 0; x < cols; ++x) {
          if (std::isnan(r[x]) && !std::isnan(f[x])) {
            Undecided p;
            p.x = x;
            p.value = {f[x], left, right[static_cast<std::size_t>(x)], a[x], b[x]};
            row.push_back(p);
          }
          if (!std::isnan(r[x])) left = r[x];
        }
      });
  const double total = static_cast<double>(rows) * cols;
  out.report.metrics["filled_fraction"] = static_cast<double>(holes) / total;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed) / total;
  out.report.time_ms = timer.elapsed_ms();
  return out;
}

EdgeRefineResult median_index(const cv::Mat& index, int ksize) {
  StageTimer timer;
  if (ksize < 1 || ksize % 2 == 0)
    throw PipelineError("params.index_median", "index_median must be odd and ≥ 1 (1 = off)");
  if (index.type() != CV_32FC1) throw PipelineError("index", "the index median needs a CV_32F index map");
  EdgeRefineResult out;
  out.report.stage = "index_median";
  out.report.model = {{"ksize_px", ksize}};
  const cv::Mat finite = index == index;
  double lo = 0.0, hi = 0.0;
  if (ksize == 1 || cv::countNonZero(finite) == 0) {
    out.index = index.clone();
    out.report.model["off"] = true;
    out.report.time_ms = timer.elapsed_ms();
    return out;
  }
  cv::minMaxLoc(index, &lo, &hi, nullptr, nullptr, finite);
  const double step = hi > lo ? (hi - lo) / 255.0 : 1.0;
  cv::Mat q(index.size(), CV_8U, cv::Scalar(0));
  cv::Mat shifted;
  index.convertTo(shifted, CV_32F, 1.0, -lo);
  shifted.convertTo(q, CV_8U, 1.0 / step);  // saturating and rounding; NaN pixels are set below
  q.setTo(0, ~finite);
  cv::medianBlur(q, q, ksize);
  out.index.create(index.size(), CV_32F);
  long changed = 0;
  for (int y = 0; y < index.rows; ++y) {
    const float* e = index.ptr<float>(y);
    const std::uint8_t* m = q.ptr<std::uint8_t>(y);
    float* o = out.index.ptr<float>(y);
    for (int x = 0; x < index.cols; ++x) {
      const float median = static_cast<float>(lo + m[x] * step);
      if (std::isnan(e[x]) || std::abs(e[x] - median) <= step) {
        o[x] = e[x];
      } else {
        o[x] = median;
        ++changed;
      }
    }
  }
  out.report.model["quantum_frames"] = step;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed) / static_cast<double>(index.total());
  out.report.time_ms = timer.elapsed_ms();
  return out;
}

void scale_confidence_by_index_spread(cv::Mat& confidence, const cv::Mat& index, int ksize, double spread) {
  if (!(spread > 0.0))
    throw PipelineError("params.confidence_spread", "confidence_spread must be > 0 frames");
  if (ksize < 1 || ksize % 2 == 0) throw PipelineError("ksize", "the spread window must be odd and ≥ 1 px");
  if (confidence.type() != CV_32FC1 || index.type() != CV_32FC1 || confidence.size() != index.size())
    throw PipelineError("confidence", "confidence and index must be CV_32F maps of one size");
  const cv::Mat finite_mask = index == index;
  cv::Mat finite;
  finite_mask.convertTo(finite, CV_32F, 1.0 / 255.0);
  cv::Mat value = index.clone();
  value.setTo(0.0f, ~finite_mask);
  cv::Mat count, sum, sum_sq;
  const cv::Size window(ksize, ksize);
  cv::boxFilter(finite, count, CV_32F, window, {-1, -1}, false, cv::BORDER_REFLECT);
  cv::boxFilter(value, sum, CV_32F, window, {-1, -1}, false, cv::BORDER_REFLECT);
  cv::boxFilter(value.mul(value), sum_sq, CV_32F, window, {-1, -1}, false, cv::BORDER_REFLECT);
  const float inv_spread_sq = static_cast<float>(1.0 / (spread * spread));
  for (int y = 0; y < index.rows; ++y) {
    const float* c = count.ptr<float>(y);
    const float* s1 = sum.ptr<float>(y);
    const float* s2 = sum_sq.ptr<float>(y);
    float* out = confidence.ptr<float>(y);
    for (int x = 0; x < index.cols; ++x) {
      if (c[x] < 0.5f) continue;
      const float mean = s1[x] / c[x];
      const float var = std::max(0.0f, s2[x] / c[x] - mean * mean);
      out[x] *= std::exp(-var * inv_spread_sq);
    }
  }
}

}  // namespace psfcam::pipeline::sweep
