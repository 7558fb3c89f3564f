#include "psfcam/pipeline/sweep/refine.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {

float parabola_offset(float before, float best, float after) {
  if (!std::isfinite(before) || !std::isfinite(after)) return 0.0f;
  const float curvature = before - 2.0f * best + after;
  if (!(curvature > 0.0f)) return 0.0f;
  return std::clamp(0.5f * (before - after) / curvature, -0.5f, 0.5f);
}

cv::Mat refine_subframe(const ScaleIndexMap& scale) {
  cv::Mat out(scale.best_frame.size(), CV_32F);
  const int cols = out.cols;
  cv::parallel_for_(cv::Range(0, out.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const int* idx = scale.best_frame.ptr<int>(y);
      const float* b = scale.cost_best.ptr<float>(y);
      const float* bb = scale.cost_before.ptr<float>(y);
      const float* ba = scale.cost_after.ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < cols; ++x) o[x] = static_cast<float>(idx[x]) + parabola_offset(bb[x], b[x], ba[x]);
    }
  });
  return out;
}

double depth_at_index(double index, const std::vector<double>& focus_distance_m) {
  const int n = static_cast<int>(focus_distance_m.size());
  if (n == 0 || std::isnan(index)) return std::numeric_limits<double>::quiet_NaN();
  auto inverse = [&](int i) {
    const double z = focus_distance_m[static_cast<std::size_t>(i)];
    return std::isinf(z) ? 0.0 : 1.0 / z;
  };
  if (n == 1) return focus_distance_m.front();
  const double t = std::clamp(index, 0.0, static_cast<double>(n - 1));
  const int i0 = std::min(static_cast<int>(std::floor(t)), n - 2);
  const double frac = t - i0;
  // Linear in 1/z: the sweep's focus steps are even in the reciprocal domain (eq 6.11–6.12).
  const double inv = (1.0 - frac) * inverse(i0) + frac * inverse(i0 + 1);
  return inv > 0.0 ? 1.0 / inv : std::numeric_limits<double>::infinity();
}

cv::Mat index_to_depth(const cv::Mat& index, const std::vector<double>& focus_distance_m) {
  for (std::size_t i = 0; i < focus_distance_m.size(); ++i)
    if (std::isnan(focus_distance_m[i]) || focus_distance_m[i] <= 0.0)
      throw PipelineError("focus_distance_m", "frame " + std::to_string(i) + " has no valid focus distance");
  cv::Mat out(index.size(), CV_32F);
  const int cols = index.cols;
  cv::parallel_for_(cv::Range(0, index.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* t = index.ptr<float>(y);
      float* z = out.ptr<float>(y);
      for (int x = 0; x < cols; ++x) z[x] = static_cast<float>(depth_at_index(t[x], focus_distance_m));
    }
  });
  return out;
}

cv::Mat confidence_map(const ScaleIndexMap& full, const cv::Mat& fill_kind, const cv::Mat& evidence) {
  cv::Mat out = minimum_contrast(full);
  const int cols = out.cols;
  cv::parallel_for_(cv::Range(0, out.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const unsigned char* k = fill_kind.ptr<unsigned char>(y);
      const float* e = evidence.empty() ? nullptr : evidence.ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < cols; ++x) {
        const float factor = k[x] == kFillReliable ? 1.0f : (k[x] == kFillPlane ? 0.5f : 0.25f);
        o[x] *= factor * (e ? e[x] : 1.0f);
      }
    }
  });
  return out;
}

cv::Mat fill_confidence(const cv::Mat& fill_kind, const cv::Mat& evidence, double min_evidence) {
  if (fill_kind.type() != CV_8UC1)
    throw PipelineError("fill_kind", "fill_confidence: fill_kind must be CV_8U");
  if (!evidence.empty() && (evidence.type() != CV_32FC1 || evidence.size() != fill_kind.size()))
    throw PipelineError("evidence", "fill_confidence: evidence must be CV_32F of fill_kind's size");
  cv::Mat out(fill_kind.size(), CV_32F);
  const float floor = static_cast<float>(min_evidence);
  for (int y = 0; y < out.rows; ++y) {
    const unsigned char* k = fill_kind.ptr<unsigned char>(y);
    const float* e = evidence.empty() ? nullptr : evidence.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < out.cols; ++x) {
      o[x] = k[x] == kFillReliable ? kConfidenceReliable
                                   : (k[x] == kFillPlane ? kConfidencePlane : kConfidenceNearest);
      if (e && e[x] < floor) o[x] *= e[x];
    }
  }
  return out;
}

}  // namespace psfcam::pipeline::sweep
