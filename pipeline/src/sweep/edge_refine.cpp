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

constexpr int kCandidates = 5;  // the pixel's own index and the four at ±radius

struct EdgePixel {
  int x = 0;
  std::array<float, kCandidates> value{};  // NaN: no candidate
  float best_measure = -1.0f;
  float chosen = std::numeric_limits<float>::quiet_NaN();
};

}  // namespace

EdgeRefineResult refine_depth_edges(const std::vector<cv::Mat>& frames, const cv::Mat& index,
                                    const EdgeRefineParams& params) {
  StageTimer timer;
  if (params.radius < 0) throw PipelineError("params.edge_refine", "edge_refine must be ≥ 0 px (0 = off)");
  if (!(params.sigma > 0.0))
    throw PipelineError("params.edge_refine_sigma", "edge_refine_sigma must be > 0 px");
  if (!(params.min_range > 0.0))
    throw PipelineError("params.edge_refine_range", "edge_refine_range must be > 0 frames");
  if (index.type() != CV_32FC1) throw PipelineError("index", "edge refinement needs a CV_32F index map");
  if (frames.empty()) throw PipelineError("frames", "edge refinement: empty stack");
  for (const auto& f : frames)
    if (f.type() != CV_32FC1 || f.size() != index.size())
      throw PipelineError("frames", "edge refinement: every frame must be CV_32F of the index map's size");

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

  const int rows = index.rows, cols = index.cols, n = static_cast<int>(frames.size());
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

  const DogParams dog{1.0, 2.0, params.sigma, 1};
  const int halo = static_cast<int>(std::ceil(4.0 * (dog.sigma_coarse_px + params.sigma))) + 1;
  std::atomic<long> zone_px{0}, changed_px{0};
  detail::for_each_stripe(rows, 0, [&](const detail::Stripe& st) {
    // The stripe's edge pixels, row by row, and which frames their candidates need.
    std::vector<std::vector<EdgePixel>> edge(static_cast<std::size_t>(st.end - st.begin));
    std::vector<int> first_row(static_cast<std::size_t>(n), rows), last_row(static_cast<std::size_t>(n), -1);
    long zone = 0;
    for (int y = st.begin; y < st.end; ++y) {
      const float* e = index.ptr<float>(y);
      const float* l = lo.ptr<float>(y);
      const float* h = hi.ptr<float>(y);
      auto& row = edge[static_cast<std::size_t>(y - st.begin)];
      for (int x = 0; x < cols; ++x) {
        if (std::isnan(e[x]) || !(h[x] - l[x] > params.min_range)) continue;
        EdgePixel p;
        p.x = x;
        p.value = {e[x], index.at<float>(std::max(0, y - rad), x),
                   index.at<float>(std::min(rows - 1, y + rad), x), e[std::max(0, x - rad)],
                   e[std::min(cols - 1, x + rad)]};
        for (float v : p.value) {
          if (std::isnan(v)) continue;
          const int f = std::clamp(static_cast<int>(std::lround(v)), 0, n - 1);
          first_row[static_cast<std::size_t>(f)] = std::min(first_row[static_cast<std::size_t>(f)], y);
          last_row[static_cast<std::size_t>(f)] = std::max(last_row[static_cast<std::size_t>(f)], y);
        }
        row.push_back(p);
        ++zone;
      }
    }
    zone_px += zone;
    if (zone == 0) return;
    // One frame at a time, measured only over the rows whose edge pixels name it.
    for (int f = 0; f < n; ++f) {
      const int y0 = first_row[static_cast<std::size_t>(f)], y1 = last_row[static_cast<std::size_t>(f)];
      if (y1 < y0) continue;
      const int read0 = std::max(0, y0 - halo), read1 = std::min(rows, y1 + 1 + halo);
      const cv::Mat measure =
          dog_focus_measure(frames[static_cast<std::size_t>(f)].rowRange(read0, read1), dog);
      for (int y = y0; y <= y1; ++y) {
        const float* m = measure.ptr<float>(y - read0);
        for (auto& p : edge[static_cast<std::size_t>(y - st.begin)])
          for (float v : p.value) {
            if (std::isnan(v) || std::clamp(static_cast<int>(std::lround(v)), 0, n - 1) != f) continue;
            if (m[p.x] > p.best_measure) {
              p.best_measure = m[p.x];
              p.chosen = v;
            }
          }
      }
    }
    long changed = 0;
    for (int y = st.begin; y < st.end; ++y) {
      float* o = out.index.ptr<float>(y);
      for (const auto& p : edge[static_cast<std::size_t>(y - st.begin)]) {
        if (std::isnan(p.chosen) || p.chosen == o[p.x]) continue;
        o[p.x] = p.chosen;
        ++changed;
      }
    }
    changed_px += changed;
  });
  const double total = static_cast<double>(rows) * cols;
  out.report.metrics["edge_fraction"] = static_cast<double>(zone_px.load()) / total;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed_px.load()) / total;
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
