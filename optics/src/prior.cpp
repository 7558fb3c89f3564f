#include "psfcam/optics/prior.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include <opencv2/imgproc.hpp>

namespace psfcam::optics {
namespace {

constexpr int kRings = 24;
constexpr double kHighestFitFrequency = 0.4;

double dft_frequency(int k, int n) { return (k <= n / 2 ? k : k - n) / static_cast<double>(n); }

cv::Mat as_unit_range_float(const cv::Mat& image, std::size_t index) {
  if (image.empty() || image.channels() != 1 || image.rows < 16 || image.cols < 16) {
    throw std::invalid_argument("images[" + std::to_string(index) + "] must be single-channel and at least 16x16");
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
  if (!std::isfinite(prior.alpha) || prior.alpha < 0) throw std::invalid_argument("prior alpha must be finite and >= 0");
  if (!(prior.scale > 0) || std::isinf(prior.scale)) throw std::invalid_argument("prior scale must be positive");
  cv::Mat radius = dft_radial_frequency(size);
  radius.at<float>(0, 0) = static_cast<float>(0.5 / std::max(size.width, size.height));
  cv::Mat a;
  cv::pow(radius, -prior.alpha, a);  // A(ξ) = scale·|ξ|^−α
  return a * prior.scale;
}

PriorFit fit_prior_exponent(const std::vector<cv::Mat>& images) {
  if (images.empty()) throw std::invalid_argument("images must not be empty");
  int min_side = std::numeric_limits<int>::max();
  for (const cv::Mat& im : images) min_side = std::min({min_side, im.rows, im.cols});
  const double lo = 2.0 / std::max(min_side, 16), hi = kHighestFitFrequency;
  const double log_lo = std::log(lo), log_step = (std::log(hi) - log_lo) / kRings;
  std::vector<double> ring_sum(kRings, 0.0), ring_log_freq(kRings, 0.0);
  std::vector<int> ring_count(kRings, 0);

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
        const double r = radius.at<float>(i, j);
        if (r < lo || r >= hi) continue;
        const int ring = std::min(kRings - 1, static_cast<int>((std::log(r) - log_lo) / log_step));
        const cv::Vec2f v = spectrum.at<cv::Vec2f>(i, j);
        // Per-pixel power: |DFT|² over the window's energy Σw² (= n for no window).
        ring_sum[static_cast<std::size_t>(ring)] += (v[0] * v[0] + v[1] * v[1]) / window_energy;
        ring_log_freq[static_cast<std::size_t>(ring)] += std::log(r);
        ++ring_count[static_cast<std::size_t>(ring)];
      }
    }
  }

  // Weighted least squares: log A = log scale − α·log |ξ|, one point per ring, weighted by its
  // number of frequencies (the variance of a ring's log mean power falls as 1/count).
  double sw = 0, sx = 0, sy = 0, sxx = 0, sxy = 0;
  int used = 0;
  std::vector<double> xs, ys, ws;
  for (int k = 0; k < kRings; ++k) {
    const auto idx = static_cast<std::size_t>(k);
    if (ring_count[idx] == 0 || !(ring_sum[idx] > 0)) continue;
    const double x = ring_log_freq[idx] / ring_count[idx], y = std::log(ring_sum[idx] / ring_count[idx]);
    const double w = ring_count[idx];
    xs.push_back(x);
    ys.push_back(y);
    ws.push_back(w);
    sw += w, sx += w * x, sy += w * y, sxx += w * x * x, sxy += w * x * y;
    ++used;
  }
  if (used < 3) throw std::invalid_argument("images have too little structure to fit a power law (fewer than 3 rings)");
  const double slope = (sw * sxy - sx * sy) / (sw * sxx - sx * sx);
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

}  // namespace psfcam::optics
