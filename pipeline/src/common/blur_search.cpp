#include "psfcam/pipeline/blur_search.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

#include "psfcam/pipeline/box_filter.hpp"

namespace psfcam::pipeline {
namespace {
constexpr float kNaNf = std::numeric_limits<float>::quiet_NaN();
}

void aggregate_local(const cv::Mat& residual, cv::Mat& energy, int radius_px) {
  CV_Assert(residual.type() == CV_32FC1 && radius_px >= 0);
  if (radius_px == 0) {
    residual.copyTo(energy);
    return;
  }
  box_mean(residual, energy, 2 * radius_px + 1);
}

HypothesisSearch::HypothesisSearch(cv::Size size, int hypothesis_count) : count_(hypothesis_count) {
  if (hypothesis_count < 1) throw std::invalid_argument("HypothesisSearch: hypothesis_count must be ≥ 1");
  if (size.width < 1 || size.height < 1) throw std::invalid_argument("HypothesisSearch: empty size");
  best_e_.create(size, CV_32FC1);
  best_e_.setTo(std::numeric_limits<float>::infinity());
  before_e_.create(size, CV_32FC1);
  before_e_.setTo(kNaNf);
  after_e_.create(size, CV_32FC1);
  after_e_.setTo(kNaNf);
  best_k_.create(size, CV_32SC1);
  best_k_.setTo(-1);
  sum_e_.create(size, CV_32FC1);
  sum_e_.setTo(0.0f);
  prev_e_.create(size, CV_32FC1);
  prev_e_.setTo(kNaNf);
}

void HypothesisSearch::add(const cv::Mat& energy) {
  CV_Assert(energy.type() == CV_32FC1 && energy.size() == best_e_.size());
  if (added_ >= count_) throw std::logic_error("HypothesisSearch: more energies than hypotheses");
  const int k = added_;
  // Rows on the cores: each pixel's running minimum is its own.
  cv::parallel_for_(cv::Range(0, energy.rows), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      const float* e = energy.ptr<float>(y);
      float* best = best_e_.ptr<float>(y);
      float* before = before_e_.ptr<float>(y);
      float* after = after_e_.ptr<float>(y);
      int* bk = best_k_.ptr<int>(y);
      float* sum = sum_e_.ptr<float>(y);
      float* prev = prev_e_.ptr<float>(y);
      for (int x = 0; x < energy.cols; ++x) {
        const float v = e[x];
        if (std::isfinite(v)) {
          sum[x] += v;
          if (v < best[x]) {
            best[x] = v;
            before[x] = prev[x];
            after[x] = kNaNf;
            bk[x] = k;
          } else if (bk[x] == k - 1) {
            after[x] = v;
          }
        }
        prev[x] = v;
      }
    }
  });
  ++added_;
}

cv::Mat HypothesisSearch::mean_energy() const {
  cv::Mat m;
  sum_e_.convertTo(m, CV_32F, 1.0 / std::max(1, added_));
  return m;
}

cv::Mat HypothesisSearch::refined_index() const {
  cv::Mat out(best_e_.size(), CV_32FC1);
  for (int y = 0; y < out.rows; ++y) {
    const float* best = best_e_.ptr<float>(y);
    const float* before = before_e_.ptr<float>(y);
    const float* after = after_e_.ptr<float>(y);
    const int* bk = best_k_.ptr<int>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < out.cols; ++x) {
      if (bk[x] < 0) {
        o[x] = kNaNf;
        continue;
      }
      double offset = 0.0;
      if (std::isfinite(before[x]) && std::isfinite(after[x])) {
        // vertex of the parabola through (−1, E−), (0, E0), (1, E+)
        const double curvature = static_cast<double>(before[x]) - 2.0 * best[x] + after[x];
        if (curvature > 0.0) {
          offset = std::clamp(0.5 * (static_cast<double>(before[x]) - after[x]) / curvature, -0.5, 0.5);
        }
      }
      o[x] = static_cast<float>(bk[x] + offset);
    }
  }
  return out;
}

cv::Mat HypothesisSearch::confidence(double noise_floor) const {
  cv::Mat out(best_e_.size(), CV_32FC1);
  const double n = std::max(1, added_);
  const double floor = std::max(0.0, noise_floor);
  for (int y = 0; y < out.rows; ++y) {
    const float* best = best_e_.ptr<float>(y);
    const float* sum = sum_e_.ptr<float>(y);
    const int* bk = best_k_.ptr<int>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < out.cols; ++x) {
      if (bk[x] < 0) {
        o[x] = 0.0f;
        continue;
      }
      const double mean = sum[x] / n;
      const double denom = mean + floor;
      o[x] = denom > 0.0 ? static_cast<float>(std::clamp((mean - best[x]) / denom, 0.0, 1.0)) : 0.0f;
    }
  }
  return out;
}

cv::Mat HypothesisSearch::at_range_end() const {
  cv::Mat first = best_k_ == 0;
  cv::Mat last = best_k_ == (count_ - 1);
  return first | last;
}

cv::Mat index_to_value(const cv::Mat& fractional_index, const std::vector<double>& values) {
  CV_Assert(fractional_index.type() == CV_32FC1 && !values.empty());
  cv::Mat out(fractional_index.size(), CV_32FC1);
  const int n = static_cast<int>(values.size());
  for (int y = 0; y < out.rows; ++y) {
    const float* in = fractional_index.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < out.cols; ++x) {
      const float f = in[x];
      if (!std::isfinite(f)) {
        o[x] = kNaNf;
        continue;
      }
      if (n == 1) {
        o[x] = static_cast<float>(values[0]);
        continue;
      }
      // extrapolate linearly by at most half a step beyond either end (the parabola's clamp)
      const int i = std::clamp(static_cast<int>(std::floor(f)), 0, n - 2);
      const double t = f - i;
      o[x] = static_cast<float>(values[i] + t * (values[i + 1] - values[i]));
    }
  }
  return out;
}

std::vector<double> linear_samples(double first, double last, int count) {
  if (count < 1) throw std::invalid_argument("linear_samples: count must be ≥ 1");
  if (count == 1) return {first};
  std::vector<double> v(static_cast<std::size_t>(count));
  for (int i = 0; i < count; ++i) v[static_cast<std::size_t>(i)] = first + (last - first) * i / (count - 1);
  return v;
}

}  // namespace psfcam::pipeline
