#include "psfcam/pipeline/sweep/all_in_focus.hpp"

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <mutex>

namespace psfcam::pipeline::sweep {

void focus_weight(const cv::Mat& frame, int d, cv::Mat& weight, cv::Mat& laplacian, cv::Mat& scratch,
                  bool prefilter) {
  // eq 6.14: V(∇²P_i(x, d)) = E[L²] − E[L]² over the d×d patch, from two normalised box filters.
  high_pass(frame, laplacian, prefilter);
  cv::sqrBoxFilter(laplacian, weight, CV_32F, cv::Size(d, d), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  cv::boxFilter(laplacian, scratch, CV_32F, cv::Size(d, d), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  // One pass for E[L²] − E[L]², clamped at 0 (rounding can leave tiny negatives).
  const int cols = weight.cols * weight.channels();
  for (int y = 0; y < weight.rows; ++y) {
    float* w = weight.ptr<float>(y);
    const float* m = scratch.ptr<float>(y);
    for (int x = 0; x < cols; ++x) w[x] = std::max(w[x] - m[x] * m[x], 0.0f);
  }
}

cv::Mat focus_weight(const cv::Mat& frame, int d, bool prefilter) {
  cv::Mat w, l, s;
  focus_weight(frame, d, w, l, s, prefilter);
  return w;
}

double noise_sigma(const cv::Mat& frame) {
  if (frame.rows < 3 || frame.cols < 3) return 0.0;
  static const cv::Mat mask = (cv::Mat_<float>(3, 3) << 1, -2, 1, -2, 4, -2, 1, -2, 1);
  cv::Mat response;
  cv::filter2D(frame, response, CV_32F, mask);
  const cv::Rect inner(1, 1, frame.cols - 2, frame.rows - 2);
  const double mean_abs = cv::mean(cv::abs(response(inner)))[0];
  return std::sqrt(CV_PI / 2.0) * mean_abs / 6.0;
}

double noise_to_texture(const std::vector<cv::Mat>& frames, double* sigma) {
  if (frames.empty()) throw PipelineError("frames", "noise estimate: empty stack");
  const std::size_t n = frames.size();
  double s = std::numeric_limits<double>::infinity();
  for (std::size_t i : {std::size_t{0}, n / 2, n - 1}) s = std::min(s, noise_sigma(frames[i]));
  // The Laplacian's variance from bands of 16 rows every 64 (a quarter of each frame): an estimate
  // of a whole-frame statistic that needs no more (the filter reads the real rows around a band).
  constexpr int kBand = 16, kPeriod = 64;
  std::vector<double> energy(n, 0.0);
  cv::parallel_for_(cv::Range(0, static_cast<int>(n)), [&](const cv::Range& range) {
    cv::Mat lap;
    for (int i = range.start; i < range.end; ++i) {
      const cv::Mat& f = frames[static_cast<std::size_t>(i)];
      double sum = 0.0, sum2 = 0.0, count = 0.0;
      for (int y = 0; y < f.rows; y += kPeriod) {
        cv::Laplacian(f.rowRange(y, std::min(f.rows, y + kBand)), lap, CV_32F, 1, 1.0, 0.0, cv::BORDER_REFLECT);
        sum += cv::sum(lap)[0];
        sum2 += lap.dot(lap);
        count += static_cast<double>(lap.total());
      }
      const double mean = sum / count;
      energy[static_cast<std::size_t>(i)] = std::max(0.0, sum2 / count - mean * mean);
    }
  });
  if (sigma) *sigma = s;
  const double texture = *std::max_element(energy.begin(), energy.end());
  return texture > 0.0 ? 20.0 * s * s / texture : 1.0;
}

AllInFocusAccumulator::AllInFocusAccumulator(cv::Size size, double eps, int power)
    : weighted_(size, CV_32F, cv::Scalar(0)),
      weights_(size, CV_32F, cv::Scalar(0)),
      plain_(size, CV_32F, cv::Scalar(0)),
      eps_(eps),
      power_(power) {
  if (power < 1 || power > 4) throw PipelineError("params.aif_power", "the weight power must be 1..4");
}

void AllInFocusAccumulator::add(const cv::Mat& frame, const cv::Mat& weight) {
  CV_Assert(frame.type() == CV_32FC1 && weight.type() == CV_32FC1 && frame.size() == weighted_.size() &&
            weight.size() == weighted_.size());
  // One pass over the image for W^power, Σ W·F, Σ W and Σ F.
  const int power = power_;
  for (int y = 0; y < frame.rows; ++y) {
    const float* f = frame.ptr<float>(y);
    const float* w = weight.ptr<float>(y);
    float* num = weighted_.ptr<float>(y);
    float* den = weights_.ptr<float>(y);
    float* sum = plain_.ptr<float>(y);
    if (power == 2) {  // the default, kept branch-free so the compiler vectorises it
      for (int x = 0; x < frame.cols; ++x) {
        const float wp = w[x] * w[x];
        num[x] += wp * f[x];
        den[x] += wp;
        sum[x] += f[x];
      }
      continue;
    }
    for (int x = 0; x < frame.cols; ++x) {
      float wp = w[x];
      for (int p = 1; p < power; ++p) wp *= w[x];
      num[x] += wp * f[x];
      den[x] += wp;
      sum[x] += f[x];
    }
  }
  ++frames_;
}

void AllInFocusAccumulator::merge(const AllInFocusAccumulator& other) {
  if (other.frames_ == 0) return;
  if (frames_ == 0) {
    other.weighted_.copyTo(weighted_);
    other.weights_.copyTo(weights_);
    other.plain_.copyTo(plain_);
    eps_ = other.eps_;
    power_ = other.power_;
  } else {
    weighted_ += other.weighted_;
    weights_ += other.weights_;
    plain_ += other.plain_;
  }
  frames_ += other.frames_;
}

cv::Mat AllInFocusAccumulator::result() const {
  if (frames_ == 0) return cv::Mat();
  // eq 6.13 with ε·mean added to the numerator: (ΣW·F + ε·F̄)/(ΣW + ε) is eq 6.13 wherever the
  // weights are non-negligible and the mean frame where they all vanish.
  const int rows = weighted_.rows, cols = weighted_.cols;
  cv::Mat out(weighted_.size(), CV_32F);
  const float eps = static_cast<float>(eps_);
  const float inv_n = 1.0f / static_cast<float>(frames_);
  cv::parallel_for_(cv::Range(0, rows), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y) {
      const float* num = weighted_.ptr<float>(y);
      const float* den = weights_.ptr<float>(y);
      const float* sum = plain_.ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < cols; ++x) o[x] = (num[x] + eps * sum[x] * inv_n) / (den[x] + eps);
    }
  });
  return out;
}

AllInFocusResult all_in_focus(const std::vector<cv::Mat>& frames, const AllInFocusParams& params) {
  StageTimer timer;
  if (frames.empty()) throw PipelineError("frames", "all-in-focus: empty stack");
  if (params.d < 3 || params.d % 2 == 0)
    throw PipelineError("params.d", "d must be an odd patch size ≥ 3, got " + std::to_string(params.d));
  const cv::Size size = frames.front().size();
  // One accumulator per worker, merged at the end (two cores, frames are independent).
  std::mutex mutex;
  AllInFocusAccumulator total(size, params.eps, params.power);
  std::vector<double> sharpness(frames.size(), 0.0);
  cv::parallel_for_(cv::Range(0, static_cast<int>(frames.size())), [&](const cv::Range& range) {
    AllInFocusAccumulator local(size, params.eps, params.power);
    cv::Mat w, l, s;
    for (int i = range.start; i < range.end; ++i) {
      focus_weight(frames[static_cast<std::size_t>(i)], params.d, w, l, s, params.prefilter);
      sharpness[static_cast<std::size_t>(i)] = cv::mean(w)[0];
      local.add(frames[static_cast<std::size_t>(i)], w);
    }
    std::lock_guard<std::mutex> lock(mutex);
    total.merge(local);
  }, cv::getNumThreads());
  AllInFocusResult result;
  result.image = total.result();
  result.report.stage = "all_in_focus";
  result.report.model["d"] = params.d;
  result.report.model["eps"] = params.eps;
  result.report.model["weight_power"] = params.power;
  result.report.model["prefilter"] = params.prefilter;
  result.report.metrics["frame_sharpness"] = sharpness;
  result.report.time_ms = timer.elapsed_ms();
  return result;
}

}  // namespace psfcam::pipeline::sweep
