#include "psfcam/pipeline/coded/spectral.hpp"

#include "psfcam/optics/psf.hpp"

#include <fftw3.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <mutex>
#include <stdexcept>

namespace psfcam::pipeline::coded {
namespace {

// FFTW's planner is not thread-safe; executing distinct plans concurrently is.
std::mutex& planner_mutex() {
  static std::mutex m;
  return m;
}

void init_fftw_threads() {
  static std::once_flag once;
  std::call_once(once, [] { fftwf_init_threads(); });
}

}  // namespace

struct RealFft2::Plans {
  float* real = nullptr;
  fftwf_complex* spec = nullptr;
  fftwf_plan fwd = nullptr;
  fftwf_plan inv = nullptr;
  ~Plans() {
    std::lock_guard<std::mutex> lock(planner_mutex());
    if (fwd) fftwf_destroy_plan(fwd);
    if (inv) fftwf_destroy_plan(inv);
    fftwf_free(real);
    fftwf_free(spec);
  }
};

RealFft2::RealFft2(int rows, int cols, int threads) : rows_(rows), cols_(cols), plans_(new Plans) {
  if (rows < 1 || cols < 1) throw std::invalid_argument("RealFft2: empty size");
  init_fftw_threads();
  const std::size_t n_real = static_cast<std::size_t>(rows) * cols;
  const std::size_t n_spec = static_cast<std::size_t>(rows) * (cols / 2 + 1);
  plans_->real = fftwf_alloc_real(n_real);
  plans_->spec = fftwf_alloc_complex(n_spec);
  std::lock_guard<std::mutex> lock(planner_mutex());
  fftwf_plan_with_nthreads(std::max(1, threads));
  // FFTW_ESTIMATE: planning in microseconds; sizes are padded to FFT-friendly ones by callers.
  plans_->fwd = fftwf_plan_dft_r2c_2d(rows, cols, plans_->real, plans_->spec, FFTW_ESTIMATE);
  plans_->inv = fftwf_plan_dft_c2r_2d(rows, cols, plans_->spec, plans_->real, FFTW_ESTIMATE);
  fftwf_plan_with_nthreads(1);
}

RealFft2::~RealFft2() = default;

void RealFft2::forward(const cv::Mat& image, cv::Mat& spectrum) {
  CV_Assert(image.type() == CV_32FC1 && image.rows == rows_ && image.cols == cols_);
  for (int y = 0; y < rows_; ++y)
    std::memcpy(plans_->real + static_cast<std::size_t>(y) * cols_, image.ptr<float>(y),
                sizeof(float) * cols_);
  fftwf_execute(plans_->fwd);
  spectrum.create(rows_, spectrum_cols(), CV_32FC2);
  const float scale = 1.0f / std::sqrt(static_cast<float>(rows_) * cols_);
  const float* src = reinterpret_cast<const float*>(plans_->spec);
  for (int y = 0; y < rows_; ++y) {
    float* dst = spectrum.ptr<float>(y);
    const float* s = src + static_cast<std::size_t>(y) * spectrum_cols() * 2;
    for (int i = 0; i < spectrum_cols() * 2; ++i) dst[i] = s[i] * scale;
  }
}

void RealFft2::inverse(const cv::Mat& spectrum, cv::Mat& image) {
  CV_Assert(spectrum.type() == CV_32FC2 && spectrum.rows == rows_ &&
            spectrum.cols == spectrum_cols());
  float* dst = reinterpret_cast<float*>(plans_->spec);
  for (int y = 0; y < rows_; ++y)
    std::memcpy(dst + static_cast<std::size_t>(y) * spectrum_cols() * 2, spectrum.ptr<float>(y),
                sizeof(float) * 2 * spectrum_cols());
  fftwf_execute(plans_->inv);  // c2r destroys its input: it is our private buffer
  image.create(rows_, cols_, CV_32FC1);
  const float scale = 1.0f / std::sqrt(static_cast<float>(rows_) * cols_);
  for (int y = 0; y < rows_; ++y) {
    float* out = image.ptr<float>(y);
    const float* s = plans_->real + static_cast<std::size_t>(y) * cols_;
    for (int x = 0; x < cols_; ++x) out[x] = s[x] * scale;
  }
}

cv::Mat area_sampling_weights(int grid_n, double blur_px) {
  const double b = std::abs(blur_px);
  const int h = std::max(0, static_cast<int>(std::ceil(b / 2.0 - 0.5)));
  const int k = 2 * h + 1;
  cv::Mat w(k, grid_n, CV_64FC1, cv::Scalar(0.0));
  if (b < 1e-9) {
    w.row(h).setTo(1.0 / grid_n);
    return w;
  }
  const double cell = b / grid_n;
  for (int i = 0; i < k; ++i) {
    const double p0 = (i - h) - 0.5, p1 = (i - h) + 0.5;
    for (int a = 0; a < grid_n; ++a) {
      // Behind the focal plane (b > 0) the pattern appears rotated 180°: reverse the cells.
      const int src = blur_px > 0 ? grid_n - 1 - a : a;
      const double c0 = -b / 2.0 + a * cell, c1 = c0 + cell;
      const double overlap = std::min(p1, c1) - std::max(p0, c0);
      if (overlap > 0) w.at<double>(i, src) = overlap;
    }
  }
  return w;
}

cv::Mat pattern_psf(const cv::Mat& transmittance, double blur_px) {
  CV_Assert(transmittance.type() == CV_32FC1 && transmittance.rows == transmittance.cols);
  return optics::aperture_psf(transmittance, blur_px);
}

cv::Mat psf_to_otf(const cv::Mat& psf, RealFft2& fft) {
  CV_Assert(psf.type() == CV_32FC1 && psf.rows % 2 == 1 && psf.cols % 2 == 1);
  const int rows = fft.rows(), cols = fft.cols();
  cv::Mat grid(rows, cols, CV_32FC1, cv::Scalar(0.0f));
  const int hy = psf.rows / 2, hx = psf.cols / 2;
  for (int y = 0; y < psf.rows; ++y) {
    const int gy = ((y - hy) % rows + rows) % rows;
    for (int x = 0; x < psf.cols; ++x) {
      const int gx = ((x - hx) % cols + cols) % cols;
      grid.at<float>(gy, gx) += psf.at<float>(y, x);  // += : kernels larger than the grid wrap
    }
  }
  cv::Mat otf;
  fft.forward(grid, otf);
  otf *= std::sqrt(static_cast<double>(rows) * cols);  // undo the per-pixel normalisation
  return otf;
}

cv::Mat inverse_prior(int rows, int cols, const NaturalImagePrior& prior) {
  const int hc = cols / 2 + 1;
  cv::Mat inv(rows, hc, CV_32FC1);
  for (int y = 0; y < rows; ++y) {
    const double fy = (y <= rows / 2 ? y : y - rows) / static_cast<double>(rows);
    for (int x = 0; x < hc; ++x) {
      const double fx = x / static_cast<double>(cols);
      const double r = std::sqrt(fx * fx + fy * fy);
      inv.at<float>(y, x) = r == 0.0 ? 0.0f : static_cast<float>(std::pow(r, prior.alpha) / prior.scale);
    }
  }
  return inv;
}

cv::Mat half_spectrum_weights(int rows, int cols) {
  const int hc = cols / 2 + 1;
  cv::Mat w(rows, hc, CV_32FC1, cv::Scalar(2.0f));
  w.col(0).setTo(1.0f);
  if (cols % 2 == 0) w.col(hc - 1).setTo(1.0f);
  return w;
}

}  // namespace psfcam::pipeline::coded
