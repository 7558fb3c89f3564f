#include "psfcam/pipeline/coded/deconvolution.hpp"

#include <algorithm>
#include <cmath>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <vector>

namespace psfcam::pipeline::coded {

DeblurMethod deblur_method_from_string(const std::string& name) {
  if (name == "wiener" || name == "wiener_prior") return DeblurMethod::kWienerPrior;
  if (name == "wiener_scalar") return DeblurMethod::kWienerScalar;
  if (name == "rl" || name == "richardson_lucy") return DeblurMethod::kRichardsonLucy;
  throw std::invalid_argument("unknown deblur method '" + name + "' (expected wiener, wiener_scalar or rl)");
}

std::string to_string(DeblurMethod m) {
  switch (m) {
    case DeblurMethod::kWienerPrior:
      return "wiener (1/f prior, eq 3.12)";
    case DeblurMethod::kWienerScalar:
      return "wiener_scalar";
    case DeblurMethod::kRichardsonLucy:
      return "richardson_lucy";
  }
  return "wiener";
}

cv::Mat pad_and_taper(const cv::Mat& image, int margin, cv::Rect* roi, double* window_energy) {
  CV_Assert(image.type() == CV_32FC1);
  margin = std::max(margin, 1);
  const int rows = fft_friendly_size(image.rows + 2 * margin);
  const int cols = fft_friendly_size(image.cols + 2 * margin);
  const int top = (rows - image.rows) / 2, left = (cols - image.cols) / 2;
  cv::Mat padded;
  padded.allocator = large_buffer_allocator();
  cv::copyMakeBorder(image, padded, top, rows - image.rows - top, left, cols - image.cols - left,
                     cv::BORDER_REFLECT_101);
  const float mean = static_cast<float>(cv::mean(image)[0]);
  // weight 1 inside the image, falling to 0 by a raised cosine across the padded band
  auto ramp = [](int i, int lo, int hi, int n) {
    if (i >= lo && i < hi) return 1.0f;
    const int d = i < lo ? lo - i : i - hi + 1;
    const int band = i < lo ? lo : n - hi;
    if (band <= 0) return 1.0f;
    return 0.5f * (1.0f + std::cos(static_cast<float>(CV_PI) * std::min(1.0f, float(d) / band)));
  };
  std::vector<float> wy(rows), wx(cols);
  for (int y = 0; y < rows; ++y) wy[y] = ramp(y, top, top + image.rows, rows);
  for (int x = 0; x < cols; ++x) wx[x] = ramp(x, left, left + image.cols, cols);
  for (int y = 0; y < rows; ++y) {
    float* p = padded.ptr<float>(y);
    for (int x = 0; x < cols; ++x) {
      const float w = wy[y] * wx[x];
      p[x] = mean + w * (p[x] - mean);
    }
  }
  if (roi) *roi = cv::Rect(left, top, image.cols, image.rows);
  if (window_energy) {  // separable window: Σw² = Σwy²·Σwx²
    double sy = 0, sx = 0;
    for (const float v : wy) sy += double(v) * v;
    for (const float v : wx) sx += double(v) * v;
    *window_energy = sy * sx / (double(rows) * cols);
  }
  return padded;
}

struct Deblurrer::Work {
  cv::Rect roi;
  std::unique_ptr<RealFft2> fft;
  std::unique_ptr<DirectOtf> otf;
  cv::Mat padded, spectrum, inv_a;
  cv::Mat columns, estimate, image;  // reused by every deblur(): kernel along x, F̂0, f̂0
};

Deblurrer::Deblurrer(const cv::Mat& image, int max_kernel_px, const DeblurSettings& s)
    : settings_(s), work_(std::make_unique<Work>()) {
  if (image.empty() || image.type() != CV_32FC1)
    throw std::invalid_argument("Deblurrer: expected a non-empty CV_32FC1 image");
  const int margin = s.margin_px >= 0 ? s.margin_px : max_kernel_px + 8;
  double window_energy = 1.0;
  work_->padded = pad_and_taper(image, margin, &work_->roi, &window_energy);
  // measured plans: one image is deblurred at many depths (wisdom makes later Deblurrers of the
  // same size plan instantly)
  work_->fft =
      std::make_unique<RealFft2>(work_->padded.rows, work_->padded.cols, s.threads, FftPlanning::kMeasure);
  work_->otf = std::make_unique<DirectOtf>(work_->padded.rows, work_->padded.cols);
  work_->spectrum.allocator = large_buffer_allocator();
  work_->fft->forward(work_->padded, work_->spectrum);
  work_->estimate = large_mat(work_->spectrum.rows, work_->spectrum.cols, CV_32FC2);
  work_->image = large_mat(work_->padded.rows, work_->padded.cols, CV_32FC1);
  if (s.fit_prior) {  // from the spectrum just made: no second transform
    try {
      prior_fit_ = fit_prior_from_spectrum(work_->spectrum, work_->padded.rows, work_->padded.cols,
                                           image.size(), window_energy, s.sigma, s.prior_fit_band_hi,
                                           s.prior.alpha, s.prior_alpha_fit);
      settings_.prior = prior_fit_->prior;
    } catch (const std::invalid_argument&) {
      // no power above the noise (a flat frame): the fixed prior stays, prior_fit() stays empty
    }
  }
  work_->inv_a = inverse_prior(work_->padded.rows, work_->padded.cols, settings_.prior);
}

Deblurrer::~Deblurrer() = default;

cv::Mat Deblurrer::deblur(const cv::Mat& psf) {
  Work& w = *work_;
  if (settings_.method == DeblurMethod::kRichardsonLucy) {
    const cv::Mat k = w.otf->otf(psf);
    // FFT-based Richardson–Lucy on the padded frame: x ← x · (k̃ ⊗ (y / (k ⊗ x))), k̃ = flipped k
    // (the conjugate spectrum).
    cv::Mat y = cv::max(w.padded, 1e-4f), x = cv::Mat(y.size(), CV_32FC1, cv::mean(y));
    cv::Mat xs, tmp, ratio, rs;
    for (int it = 0; it < settings_.rl_iterations; ++it) {
      w.fft->forward(x, xs);
      cv::mulSpectrums(xs, k, tmp, 0);
      w.fft->inverse(tmp, tmp);
      cv::divide(y, cv::max(tmp, 1e-6f), ratio);
      w.fft->forward(ratio, rs);
      cv::mulSpectrums(rs, k, tmp, 0, true);
      w.fft->inverse(tmp, tmp);
      cv::multiply(x, tmp, x);
    }
    return x(w.roi).clone();
  }
  // The OTF is made row by row where it is used (direct DFT of the small kernel) and never stored;
  // the rows are shared between threads, the inverse FFT is threaded by FFTW.
  const float s2 = static_cast<float>(settings_.sigma * settings_.sigma);
  const bool prior = settings_.method == DeblurMethod::kWienerPrior;
  const float lambda = static_cast<float>(settings_.lambda);
  // the spectrum is per-pixel normalised: the unnormalised inverse needs 1/sqrt(rows·cols) more
  const float g = static_cast<float>(1.0 / std::sqrt(double(w.padded.rows) * w.padded.cols));
  w.otf->transform_columns(psf, w.columns);
  const int n = w.spectrum.cols;
  cv::parallel_for_(
      cv::Range(0, w.spectrum.rows / 2 + 1),
      [&](const cv::Range& range) {
        // the OTF's rows in mirror pairs (u and −u share their products): re, im, re(−u), im(−u)
        std::vector<float> krow(4 * n);
        auto deblur_row = [&](int r, const float* k_re, const float* k_im) {
          const float* f = w.spectrum.ptr<float>(r);
          const float* ia = w.inv_a.ptr<float>(r);
          float* o = w.estimate.ptr<float>(r);
          for (int c = 0; c < n; ++c) {
            const float kr = k_re[c], ki = k_im[c], fr = f[2 * c], fi = f[2 * c + 1];
            // eq 3.12: F̂0 = F·K̄ / (|K|² + σ²/A); scalar baseline: |K|² + λ
            const float den = kr * kr + ki * ki + (prior ? s2 * ia[c] : lambda);
            const float inv = den > 0 ? g / den : 0.0f;  // σ = 0 or λ = 0 can leave a bin empty
            // F·K̄ = (fr + i fi)(kr − i ki)
            o[2 * c] = (fr * kr + fi * ki) * inv;
            o[2 * c + 1] = (fi * kr - fr * ki) * inv;
          }
        };
        float* k = krow.data();
        for (int r = range.start; r < range.end; ++r) {
          w.otf->row_pair(w.columns, r, k, k + n, k + 2 * n, k + 3 * n);
          deblur_row(r, k, k + n);
          const int mirror = w.otf->mirror_row(r);
          if (mirror != r) deblur_row(mirror, k + 2 * n, k + 3 * n);
        }
      },
      settings_.threads);
  w.fft->inverse_unnormalised(w.estimate, w.image);
  cv::Mat deblurred = large_mat(w.roi.height, w.roi.width, CV_32FC1);
  w.image(w.roi).copyTo(deblurred);
  return deblurred;
}

double Deblurrer::neg_log_evidence(const cv::Mat& psf) {
  Work& w = *work_;
  const cv::Mat k = w.otf->otf(psf);
  const double s2 = settings_.sigma * settings_.sigma;
  const cv::Mat weights = half_spectrum_weights(w.padded.rows, w.padded.cols);
  std::vector<float> signal, power, weight;  // A|K|², |F|², multiplicity per bin
  signal.reserve(k.total());
  for (int r = 0; r < k.rows; ++r) {
    const cv::Vec2f* f = w.spectrum.ptr<cv::Vec2f>(r);
    const cv::Vec2f* kk = k.ptr<cv::Vec2f>(r);
    const float* ia = w.inv_a.ptr<float>(r);
    const float* wt = weights.ptr<float>(r);
    for (int c = 0; c < k.cols; ++c) {
      if (ia[c] == 0.0f) continue;
      signal.push_back((kk[c][0] * kk[c][0] + kk[c][1] * kk[c][1]) / ia[c]);
      power.push_back(f[c][0] * f[c][0] + f[c][1] * f[c][1]);
      weight.push_back(wt[c]);
    }
  }
  // The prior's scale is fitted per hypothesis (type-II maximum likelihood, golden section over
  // log scale): a scene brighter or flatter than the nominal prior must not masquerade as blur.
  auto energy = [&](double log_scale) {
    const double g = std::exp(log_scale);
    double sum = 0.0, n = 0.0;
    for (std::size_t i = 0; i < signal.size(); ++i) {
      const double var = g * signal[i] + s2;
      sum += weight[i] * (power[i] / var + std::log(var));
      n += weight[i];
    }
    return sum / n;
  };
  double a = -6.0, b = 6.0;
  const double phi = 0.5 * (std::sqrt(5.0) - 1.0);
  double x1 = b - phi * (b - a), x2 = a + phi * (b - a), e1 = energy(x1), e2 = energy(x2);
  for (int it = 0; it < 30; ++it) {
    if (e1 < e2) {
      b = x2, x2 = x1, e2 = e1, x1 = b - phi * (b - a), e1 = energy(x1);
    } else {
      a = x1, x1 = x2, e1 = e2, x2 = a + phi * (b - a), e2 = energy(x2);
    }
  }
  return std::min(e1, e2);
}

cv::Mat deblur(const cv::Mat& image, const cv::Mat& psf, const DeblurSettings& settings) {
  Deblurrer d(image, std::max(psf.rows, psf.cols), settings);
  return d.deblur(psf);
}

BlurSearch deblur_search(const cv::Mat& image, const cv::Mat& transmittance,
                         const std::vector<double>& blurs_px, const DeblurSettings& settings) {
  if (blurs_px.empty()) throw std::invalid_argument("deblur_search: no blur hypotheses");
  double bmax = 0;
  for (double b : blurs_px) bmax = std::max(bmax, std::abs(b));
  Deblurrer d(image, static_cast<int>(std::ceil(bmax)) + 2, settings);
  BlurSearch out;
  out.blur_px = blurs_px;
  double best = 1e300;
  for (std::size_t i = 0; i < blurs_px.size(); ++i) {
    const double e = d.neg_log_evidence(pattern_psf(transmittance, blurs_px[i]));
    out.energy.push_back(e);
    if (e < best) best = e, out.best = static_cast<int>(i);
  }
  out.best_blur_px = blurs_px[out.best];
  out.deblurred = d.deblur(pattern_psf(transmittance, out.best_blur_px));
  out.prior = d.prior();
  out.prior_fit = d.prior_fit();
  return out;
}

}  // namespace psfcam::pipeline::coded
