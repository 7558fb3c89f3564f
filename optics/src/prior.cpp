#include "psfcam/optics/prior.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <string>

namespace psfcam::optics {
namespace {

constexpr int kRings = 24;
constexpr double kHighestFitFrequency = 0.4;

double dft_frequency(int k, int n) { return (k <= n / 2 ? k : k - n) / static_cast<double>(n); }

cv::Mat as_unit_range_float(const cv::Mat& image, std::size_t index) {
  if (image.empty() || image.channels() != 1 || image.rows < 16 || image.cols < 16) {
    throw std::invalid_argument("images[" + std::to_string(index) +
                                "] must be single-channel and at least 16x16");
  }
  double scale = 1.0;
  if (image.depth() == CV_8U) scale = 1.0 / 255;
  if (image.depth() == CV_16U) scale = 1.0 / 65535;
  cv::Mat out;
  image.convertTo(out, CV_32F, scale);
  return out;
}

}  // namespace

cv::Mat dft_radial_frequency(cv::Size size) {
  if (size.width <= 0 || size.height <= 0) throw std::invalid_argument("size must be positive");
  cv::Mat radius(size, CV_32F);
  for (int i = 0; i < size.height; ++i) {
    const double fy = dft_frequency(i, size.height);
    auto* row = radius.ptr<float>(i);
    for (int j = 0; j < size.width; ++j) {
      const double fx = dft_frequency(j, size.width);
      row[j] = static_cast<float>(std::sqrt(fx * fx + fy * fy));
    }
  }
  return radius;
}

cv::Mat prior_power_spectrum(cv::Size size, const PowerLawPrior& prior) {
  if (!std::isfinite(prior.alpha) || prior.alpha < 0)
    throw std::invalid_argument("prior alpha must be finite and >= 0");
  if (!(prior.scale > 0) || std::isinf(prior.scale))
    throw std::invalid_argument("prior scale must be positive");
  cv::Mat radius = dft_radial_frequency(size);
  radius.at<float>(0, 0) = static_cast<float>(0.5 / std::max(size.width, size.height));
  cv::Mat a;
  cv::pow(radius, -prior.alpha, a);  // A(ξ) = scale·|ξ|^−α
  return a * prior.scale;
}

PowerSpectrumRings::PowerSpectrumRings(double lo, double hi, int rings)
    : lo_(lo),
      hi_(hi),
      power_sum_(static_cast<std::size_t>(std::max(rings, 0)), 0.0),
      log_frequency_sum_(power_sum_.size(), 0.0),
      count_(power_sum_.size(), 0.0) {
  if (!(lo > 0) || !(hi > lo) || !std::isfinite(hi) || rings < 1)
    throw std::invalid_argument("PowerSpectrumRings: expected 0 < lo < hi and at least one ring");
  log_lo_ = std::log(lo);
  log_step_ = (std::log(hi) - log_lo_) / rings;
}

void PowerSpectrumRings::add(double radius, double power, double multiplicity) {
  if (!(radius >= lo_) || radius >= hi_) return;
  const double log_r = std::log(radius);
  const auto ring =
      static_cast<std::size_t>(std::min(rings() - 1, static_cast<int>((log_r - log_lo_) / log_step_)));
  power_sum_[ring] += multiplicity * power;
  log_frequency_sum_[ring] += multiplicity * log_r;
  count_[ring] += multiplicity;
}

double PowerSpectrumRings::mean_power(int ring) const {
  const auto k = static_cast<std::size_t>(ring);
  return count_[k] > 0 ? power_sum_[k] / count_[k] : std::numeric_limits<double>::quiet_NaN();
}

double PowerSpectrumRings::mean_log_frequency(int ring) const {
  const auto k = static_cast<std::size_t>(ring);
  return count_[k] > 0 ? log_frequency_sum_[k] / count_[k] : std::numeric_limits<double>::quiet_NaN();
}

PriorFit fit_power_law(const PowerSpectrumRings& rings, const PowerLawFitOptions& options) {
  std::vector<double> xs, ys, ws;
  for (int k = 0; k < rings.rings(); ++k) {
    if (!(rings.count(k) > 0)) continue;
    const double signal = rings.mean_power(k) - options.noise_power;
    if (!(signal > 0)) continue;
    xs.push_back(rings.mean_log_frequency(k));
    ys.push_back(std::log(signal));
    ws.push_back(rings.count(k));
  }
  const int used = static_cast<int>(xs.size());
  const int needed = options.fixed_alpha ? 2 : 3;
  if (used < needed)
    throw std::invalid_argument("too little structure above the noise to fit a power law (" +
                                std::to_string(used) + " usable rings, need " + std::to_string(needed) + ")");
  // log A = log scale − α·log |ξ|
  double sw = 0, sx = 0, sy = 0, sxx = 0, sxy = 0;
  for (std::size_t k = 0; k < xs.size(); ++k) {
    sw += ws[k], sx += ws[k] * xs[k], sy += ws[k] * ys[k], sxx += ws[k] * xs[k] * xs[k],
        sxy += ws[k] * xs[k] * ys[k];
  }
  const double slope =
      options.fixed_alpha ? -*options.fixed_alpha : (sw * sxy - sx * sy) / (sw * sxx - sx * sx);
  const double intercept = (sy - slope * sx) / sw;
  PriorFit fit;
  fit.prior.alpha = -slope;
  fit.prior.scale = std::exp(intercept);
  fit.bins_used = used;
  double sq = 0;
  for (std::size_t k = 0; k < xs.size(); ++k) sq += ws[k] * std::pow(ys[k] - (intercept + slope * xs[k]), 2);
  fit.rms_log_residual = std::sqrt(sq / sw);
  return fit;
}

PriorFit fit_prior_exponent(const std::vector<cv::Mat>& images) {
  if (images.empty()) throw std::invalid_argument("images must not be empty");
  int min_side = std::numeric_limits<int>::max();
  for (const cv::Mat& im : images) min_side = std::min({min_side, im.rows, im.cols});
  PowerSpectrumRings rings(2.0 / std::max(min_side, 16), kHighestFitFrequency, kRings);
  for (std::size_t n = 0; n < images.size(); ++n) {
    cv::Mat f = as_unit_range_float(images[n], n);
    f -= cv::mean(f)[0];
    cv::Mat window;
    cv::createHanningWindow(window, f.size(), CV_32F);
    f = f.mul(window);
    const double window_energy = cv::sum(window.mul(window))[0];
    cv::Mat spectrum;
    cv::dft(f, spectrum, cv::DFT_COMPLEX_OUTPUT);
    const cv::Mat radius = dft_radial_frequency(f.size());
    for (int i = 0; i < spectrum.rows; ++i) {
      for (int j = 0; j < spectrum.cols; ++j) {
        const cv::Vec2f v = spectrum.at<cv::Vec2f>(i, j);
        // per-pixel power: |DFT|² over the window's energy Σw² (= n for no window)
        rings.add(radius.at<float>(i, j), (v[0] * v[0] + v[1] * v[1]) / window_energy);
      }
    }
  }
  try {
    return fit_power_law(rings);
  } catch (const std::invalid_argument&) {
    throw std::invalid_argument("images have too little structure to fit a power law (fewer than 3 rings)");
  }
}

}  // namespace psfcam::optics
