#pragma once
// Synthetic images shared by the unit tests and the benchmarks: textures with a known spectrum
// and exact convolution with a PSF. Header-only; include dir tests/support.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <vector>

namespace psfcam::testing {

// White Gaussian noise shaped in the Fourier domain: every frequency ξ (cycles/px, |ξ| > 0) is
// multiplied by gain(|ξ|), DC by 0. CV_32FC1, not rescaled.
template <class Gain>
cv::Mat shaped_noise(cv::Size size, std::uint64_t seed, Gain gain) {
  cv::RNG rng(seed);
  cv::Mat noise(size, CV_32F);
  rng.fill(noise, cv::RNG::NORMAL, 0.0, 1.0);
  cv::Mat spectrum;
  cv::dft(noise, spectrum, cv::DFT_COMPLEX_OUTPUT);
  for (int y = 0; y < size.height; ++y) {
    const double fy = (y <= size.height / 2 ? y : y - size.height) / static_cast<double>(size.height);
    auto* row = spectrum.ptr<cv::Vec2f>(y);
    for (int x = 0; x < size.width; ++x) {
      const double fx = (x <= size.width / 2 ? x : x - size.width) / static_cast<double>(size.width);
      const double f = std::hypot(fx, fy);
      row[x] *= f > 0 ? static_cast<float>(gain(f)) : 0.0f;
    }
  }
  cv::Mat image;
  cv::idft(spectrum, image, cv::DFT_REAL_OUTPUT | cv::DFT_SCALE);
  return image;
}

// Power spectrum ∝ 1/|ξ|^(2·slope), scaled to [lo, hi].
inline cv::Mat one_over_f_texture(cv::Size size, std::uint64_t seed, double slope = 1.0, double lo = 0.15,
                                  double hi = 0.85) {
  cv::Mat tex = shaped_noise(size, seed, [slope](double f) { return std::pow(f, -slope); });
  cv::normalize(tex, tex, lo, hi, cv::NORM_MINMAX);
  return tex;
}

// Zero-mean Gaussian noise whose expected per-pixel power spectrum is exactly scale·|ξ|^−alpha
// (ξ in cycles/px, E|DFT|²/n): white noise (E|DFT|²/n = 1) shaped by the square root of that
// power, no power at DC. The ground truth of the prior fits.
inline cv::Mat power_law_image(cv::Size size, double alpha, double scale, std::uint64_t seed) {
  return shaped_noise(size, seed,
                      [alpha, scale](double f) { return std::sqrt(scale * std::pow(f, -alpha)); });
}

// A roughly 1/f texture from white noise summed over octave Gaussian scales (weight = scale),
// scaled to [0.15, 0.85]. CV_32FC1 rows × cols.
inline cv::Mat octave_texture(int rows, int cols, int seed,
                              std::initializer_list<double> scales = {1.0, 2.0, 4.0, 8.0}) {
  cv::RNG rng(seed);
  cv::Mat sum(rows, cols, CV_32FC1, cv::Scalar(0));
  for (double s : scales) {
    cv::Mat n(rows, cols, CV_32FC1);
    rng.fill(n, cv::RNG::NORMAL, 0, 1);
    cv::GaussianBlur(n, n, cv::Size(0, 0), s);
    sum += n * s;
  }
  cv::normalize(sum, sum, 0.15, 0.85, cv::NORM_MINMAX);
  return sum;
}

// sharp ⊗ psf, a true convolution (filter2D correlates, so it gets the flipped kernel).
inline cv::Mat convolve(const cv::Mat& sharp, const cv::Mat& psf) {
  cv::Mat flipped, out;
  cv::flip(psf, flipped, -1);
  cv::filter2D(sharp, out, CV_32F, flipped, cv::Point(-1, -1), 0, cv::BORDER_REFLECT);
  return out;
}

// sharp ⊗ psf plus white Gaussian noise of std `sigma` (deterministic for `seed`).
inline cv::Mat convolve_with_noise(const cv::Mat& sharp, const cv::Mat& psf, double sigma, int seed) {
  cv::Mat out = convolve(sharp, psf);
  cv::Mat n(out.size(), CV_32FC1);
  cv::RNG(seed).fill(n, cv::RNG::NORMAL, 0, sigma);
  return out + n;
}

// Median of a CV_32FC1 map `border` px inside its edges.
inline double median_inner(const cv::Mat& m, int border) {
  std::vector<float> v;
  for (int y = border; y < m.rows - border; ++y)
    for (int x = border; x < m.cols - border; ++x) v.push_back(m.at<float>(y, x));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

}  // namespace psfcam::testing
