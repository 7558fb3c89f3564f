#include "psfcam/pipeline/coded/pair_dfd.hpp"

#include <algorithm>
#include <array>
#include <bit>
#include <chrono>
#include <cmath>
#include <complex>
#include <cstdint>
#include <cstring>
#include <exception>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <numbers>
#include <opencv2/core/hal/intrin.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <set>
#include <stdexcept>
#include <string>
#include <thread>

#include "psfcam/optics/thin_lens.hpp"
#include "psfcam/pipeline/box_filter.hpp"
#include "psfcam/pipeline/coded/deconvolution.hpp"
#include "psfcam/pipeline/coded/pair_spacing.hpp"
#include "psfcam/pipeline/confidence_spread.hpp"
#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline::coded {

BlurMap same_focus_blur_map() {
  return [](double v) { return std::make_pair(v, v); };
}

BlurMap two_focus_blur_map(double focal_length_mm, double f_number, double pixel_pitch_um, double focus1_m,
                           double focus2_m, bool lens_moves) {
  if (!(focal_length_mm > 0) || !(f_number > 0) || !(pixel_pitch_um > 0))
    throw PipelineError("rig.optics",
                        "two focus settings need the focal length, f-number and pixel pitch > 0");
  if (!(focus1_m > focal_length_mm * 1e-3) || !(focus2_m > focal_length_mm * 1e-3))
    throw PipelineError("focus_distance_m", "both focus distances must lie beyond the focal length");
  const double f = focal_length_mm;
  const double s1 = optics::lens_sensor_for_focus_mm(f, focus1_m);
  const double s2 = optics::lens_sensor_for_focus_mm(f, focus2_m);
  const double ratio = s2 / s1;
  const double aperture_px = f / f_number / (pixel_pitch_um * 1e-3);
  if (!lens_moves)  // blur is affine in inverse depth for each image, so image 2's is affine in image 1's
    return [ratio, aperture_px](double b1) {
      return std::make_pair(b1, ratio * b1 + aperture_px * (ratio - 1.0));
    };
  return [f, s1, s2, aperture_px](double b1) {
    const double inv_v1 = (b1 / aperture_px + 1.0) / s1;                 // b1 = A(s1/v1 − 1)/pitch
    const double inv_z2 = 1.0 / (1.0 / (1.0 / f - inv_v1) + (s1 - s2));  // lens s1 − s2 farther away
    return std::make_pair(b1, aperture_px * (s2 * (1.0 / f - inv_z2) - 1.0));
  };
}

CubicFit::CubicFit(const double* x, int n) : n_(n), x_(x, x + n) {
  if (n < 4) return;  // too few samples for a cubic: minimum() keeps the best sample
  // Least-squares cubic in t = x − x0 (well conditioned for 5 points): c = (AᵀA)⁺·Aᵀ·w. The matrix
  // depends on the sample positions only, so it is made once and reused for every pixel.
  x0_ = x[n / 2];
  cv::Mat a(n, 4, CV_64FC1);
  for (int i = 0; i < n; ++i) {
    const double t = x[i] - x0_;
    a.at<double>(i, 0) = 1, a.at<double>(i, 1) = t, a.at<double>(i, 2) = t * t,
                    a.at<double>(i, 3) = t * t * t;
  }
  cv::Mat ata_inv;
  cv::invert(a.t() * a, ata_inv, cv::DECOMP_SVD);
  const cv::Mat m = ata_inv * a.t();  // 4 × n
  m_.assign(m.begin<double>(), m.end<double>());
}

double CubicFit::minimum(const double* w, double lo, double hi) const {
  if (n_ < 4) {
    int b = 0;
    for (int i = 1; i < n_; ++i)
      if (w[i] < w[b]) b = i;
    return x_[b];
  }
  double c[4] = {0, 0, 0, 0};
  for (int r = 0; r < 4; ++r)
    for (int i = 0; i < n_; ++i) c[r] += m_[r * n_ + i] * w[i];
  auto f = [&](double t) { return c[0] + t * (c[1] + t * (c[2] + t * c[3])); };
  double best_t = lo - x0_, best_v = f(lo - x0_);
  const double v_hi = f(hi - x0_);
  if (v_hi < best_v) best_t = hi - x0_, best_v = v_hi;
  // stationary points: 3c3 t² + 2c2 t + c1 = 0
  const double qa = 3 * c[3], qb = 2 * c[2], qc = c[1];
  double roots[2];
  int n_roots = 0;
  if (std::abs(qa) < 1e-15) {
    if (std::abs(qb) > 1e-15) roots[n_roots++] = -qc / qb;
  } else {
    const double disc = qb * qb - 4 * qa * qc;
    if (disc >= 0) {
      roots[n_roots++] = (-qb + std::sqrt(disc)) / (2 * qa);
      roots[n_roots++] = (-qb - std::sqrt(disc)) / (2 * qa);
    }
  }
  for (int i = 0; i < n_roots; ++i) {
    const double t = roots[i];
    if (t + x0_ < lo || t + x0_ > hi) continue;
    const double v = f(t);
    if (v < best_v) best_v = v, best_t = t;
  }
  return best_t + x0_;
}

double cubic_minimum(const double* x, const double* w, int n, double lo, double hi) {
  return CubicFit(x, n).minimum(w, lo, hi);
}

namespace {

// a() on this thread and b() on another one (both here when threads < 2).
void in_parallel(int threads, const std::function<void()>& a, const std::function<void()>& b) {
  if (threads < 2) {
    a();
    b();
    return;
  }
  std::exception_ptr error;
  std::thread other([&] {
    try {
      b();
    } catch (...) {
      error = std::current_exception();
    }
  });
  try {
    a();
  } catch (...) {
    other.join();
    throw;
  }
  other.join();
  if (error) std::rethrow_exception(error);
}

// One row of the pair's spectra: the images' spectra a, b (interleaved complex), 1/A, the two
// OTF rows (real and imaginary parts apart) and where the results go.
struct WienerRow {
  const float *a, *b, *ia, *k1r, *k1i, *k2r, *k2i;
  float *ra, *rb;
};
struct WienerGains {
  float w1, w2;  // 1/σ1², 1/σ2²
  float g1, g2;  // the inverse transform's scale, image 2's also times σ1/σ2
};

// F̂0 = (F1K̄1/σ1² + F2K̄2/σ2²) / (|K1|²/σ1² + |K2|²/σ2² + 1/A) per bin: eq 4.3 with each image
// weighted by its own noise (σ1 = σ2 gives eq 4.3 exactly), for a float or a vector of them (the
// same operations in the same order, so every lane count gives the same values). den > 0 in every
// bin: K_i(0) = 1 (unit-sum PSFs) at DC, 1/A > 0 elsewhere; no guard, so the loops vectorise.
template <typename V>
struct Bins {
  V ar, ai, br, bi, k1r, k1i, k2r, k2i;
};
template <typename V>
void wiener_estimate(const Bins<V>& v, V ia, V w1, V w2, V one, V& fr, V& fi) {
  const V nr = w1 * (v.ar * v.k1r + v.ai * v.k1i) + w2 * (v.br * v.k2r + v.bi * v.k2i);
  const V ni = w1 * (v.ai * v.k1r - v.ar * v.k1i) + w2 * (v.bi * v.k2r - v.br * v.k2i);
  const V den = w1 * (v.k1r * v.k1r + v.k1i * v.k1i) + w2 * (v.k2r * v.k2r + v.k2i * v.k2i) + ia;
  const V inv = one / den;
  fr = nr * inv, fi = ni * inv;
}

// The residual spectra F̂0·K_i − F_i (eq 4.12) of the bins, scaled by g1 and g2.
template <typename V>
void residuals(const Bins<V>& v, V fr, V fi, V g1, V g2, V& r1r, V& r1i, V& r2r, V& r2i) {
  r1r = g1 * (fr * v.k1r - fi * v.k1i - v.ar);
  r1i = g1 * (fr * v.k1i + fi * v.k1r - v.ai);
  r2r = g2 * (fr * v.k2r - fi * v.k2i - v.br);
  r2i = g2 * (fr * v.k2i + fi * v.k2r - v.bi);
}

// ra, rb ← the residual spectra, scaled for the inverse transform. Four bins at a time with
// OpenCV's universal intrinsics (SSE2 here, NEON on AArch64): the compiler leaves this loop scalar
// (its interleaved loads and stores), which made it the hypotheses' costliest pass after the FFTs.
void wiener_residual_row(int n, const WienerRow& r, const WienerGains& g) {
  int x = 0;
#if CV_SIMD128
  using V4 = cv::v_float32x4;
  const V4 w1 = cv::v_setall_f32(g.w1), w2 = cv::v_setall_f32(g.w2), one = cv::v_setall_f32(1.0f);
  const V4 g1 = cv::v_setall_f32(g.g1), g2 = cv::v_setall_f32(g.g2);
  for (; x + 4 <= n; x += 4) {
    Bins<V4> v;
    cv::v_load_deinterleave(r.a + 2 * x, v.ar, v.ai);
    cv::v_load_deinterleave(r.b + 2 * x, v.br, v.bi);
    v.k1r = cv::v_load(r.k1r + x), v.k1i = cv::v_load(r.k1i + x);
    v.k2r = cv::v_load(r.k2r + x), v.k2i = cv::v_load(r.k2i + x);
    V4 fr, fi, r1r, r1i, r2r, r2i;
    wiener_estimate(v, cv::v_load(r.ia + x), w1, w2, one, fr, fi);
    residuals(v, fr, fi, g1, g2, r1r, r1i, r2r, r2i);
    cv::v_store_interleave(r.ra + 2 * x, r1r, r1i);
    cv::v_store_interleave(r.rb + 2 * x, r2r, r2i);
  }
#endif
  for (; x < n; ++x) {
    const Bins<float> v{r.a[2 * x], r.a[2 * x + 1], r.b[2 * x], r.b[2 * x + 1],
                        r.k1r[x],   r.k1i[x],       r.k2r[x],   r.k2i[x]};
    float fr, fi;
    wiener_estimate(v, r.ia[x], g.w1, g.w2, 1.0f, fr, fi);
    residuals(v, fr, fi, g.g1, g.g2, r.ra[2 * x], r.ra[2 * x + 1], r.rb[2 * x], r.rb[2 * x + 1]);
  }
}

// ra ← F̂0, scaled for the inverse transform (rb unused); the compiler vectorises this one.
void wiener_estimate_row(int n, const WienerRow& r, const WienerGains& gains) {
  const WienerGains g = gains;
  for (int x = 0; x < n; ++x) {
    const Bins<float> v{r.a[2 * x], r.a[2 * x + 1], r.b[2 * x], r.b[2 * x + 1],
                        r.k1r[x],   r.k1i[x],       r.k2r[x],   r.k2i[x]};
    float fr, fi;
    wiener_estimate(v, r.ia[x], g.w1, g.w2, 1.0f, fr, fi);
    r.ra[2 * x] = g.g1 * fr;
    r.ra[2 * x + 1] = g.g1 * fi;
  }
}

// One thread's FFT plans and buffers, made once and reused by every hypothesis it evaluates.
struct PairWorker {
  PairWorker(int rows, int cols)
      : fft(rows, cols, 1, FftPlanning::kMeasure),
        r1(large_mat(rows, cols / 2 + 1, CV_32FC2)),
        r2(large_mat(rows, cols / 2 + 1, CV_32FC2)),
        s1(large_mat(rows, cols, CV_32FC1)),
        s2(large_mat(rows, cols, CV_32FC1)),
        k1(4 * (cols / 2 + 1)),
        k2(4 * (cols / 2 + 1)) {}
  RealFft2 fft;
  cv::Mat cols1, cols2;       // the two kernels transformed along x (DirectOtf)
  cv::Mat r1, r2;             // residual spectra, then F̂0 (destroyed by the inverse FFT)
  cv::Mat s1, s2;             // their images
  std::vector<float> k1, k2;  // two OTF rows each (u and −u): real parts, then imaginary parts
};

// Evaluates depth hypotheses against one registered pair. The image spectra are made once; each
// hypothesis needs its two OTFs (direct DFT of the small kernels, row by row, never stored whole),
// the two residual images (two inverse FFTs) and a box filter. The deblurred estimate F̂0 is not
// transformed back per hypothesis: only the hypotheses pixels chose are (deblurred()).
// Thread-safe for distinct workers.
class PairEvaluator {
 public:
  // band_hi1, band_hi2: each image's prior-fit band (flat_otf_frequency of its largest blur),
  // used when s.fit_prior.
  PairEvaluator(const cv::Mat& i1, const cv::Mat& i2, const cv::Mat& t1, const cv::Mat& t2, int max_kernel_px,
                const PairDfdSettings& s, double band_hi1 = 0.4, double band_hi2 = 0.4)
      : t1_(t1), t2_(t2), s_(s) {
    const int margin = max_kernel_px + 8;
    cv::Mat p1, p2;
    double energy1 = 1.0, energy2 = 1.0;
    in_parallel(
        s.threads, [&] { p1 = pad_and_taper(i1, margin, &roi_, &energy1); },
        [&] { p2 = pad_and_taper(i2, margin, nullptr, &energy2); });
    rows_ = p1.rows, cols_ = p1.cols;
    otf_ = std::make_unique<DirectOtf>(rows_, cols_);
    PairWorker& w1 = worker(0);
    PairWorker& w2 = worker(s.threads > 1 ? 1 : 0);
    f1_.allocator = f2_.allocator = large_buffer_allocator();
    // image spectra are computed once and reused by every hypothesis
    in_parallel(
        s.threads, [&] { w1.fft.forward(p1, f1_); }, [&] { w2.fft.forward(p2, f2_); });
    if (s.fit_prior) {  // from the spectra just made: no extra transform
      std::optional<ImagePriorFit> fits[2];
      const cv::Mat* spectra[2] = {&f1_, &f2_};
      const double energies[2] = {energy1, energy2}, sigmas[2] = {s.sigma1, s.sigma2},
                   bands[2] = {band_hi1, band_hi2};
      prior_fit_report_ = nlohmann::json::object();
      for (int i = 0; i < 2; ++i) {
        const std::string key = i == 0 ? "image_1" : "image_2";
        try {
          fits[i] = fit_prior_from_spectrum(*spectra[i], rows_, cols_, roi_.size(), energies[i], sigmas[i],
                                            bands[i], s.prior.alpha, s.prior_alpha_fit);
          prior_fit_report_[key] = fits[i]->to_json();
        } catch (const std::invalid_argument& e) {  // e.g. a flat frame: no power above the noise
          prior_fit_report_[key] = {{"error", e.what()}};
        }
      }
      // the less blurred image: its flat band reaches higher and its power is least lowered by blur
      int use = -1;
      if (fits[0]) use = 0;
      if (fits[1] && (use < 0 || fits[1]->flat_frequency > fits[0]->flat_frequency)) use = 1;
      if (use >= 0) {
        // the depth search holds the exponent (its scale fitted at α held); the all-in-focus
        // image, an estimate of the scene's own spectrum, takes the exponent the fit chose
        s_.prior = fits[use]->held;
        image_prior_ = fits[use]->prior;
        prior_fit_report_["used"] = use == 0 ? "image_1" : "image_2";
      } else {
        prior_fit_report_["used"] = "none: the fixed scale was kept";
      }
      prior_fitted_ = use >= 0;
    }
    inv_a_ = inverse_prior(rows_, cols_, s_.prior);
    if (!image_prior_) image_prior_ = s_.prior;
    if (image_prior_->alpha != s_.prior.alpha || image_prior_->scale != s_.prior.scale)
      inv_a_image_ = inverse_prior(rows_, cols_, *image_prior_);
  }

  const NaturalImagePrior& prior() const { return s_.prior; }
  const NaturalImagePrior& image_prior() const { return *image_prior_; }
  bool prior_fitted() const { return prior_fitted_; }
  const nlohmann::json& prior_fit_report() const { return prior_fit_report_; }

  // Worker i (made on first use; planning is serialised inside RealFft2).
  PairWorker& worker(int i) {
    std::lock_guard<std::mutex> lock(workers_mutex_);
    while (static_cast<int>(workers_.size()) <= i)
      workers_.push_back(std::make_unique<PairWorker>(rows_, cols_));
    return *workers_[i];
  }

  // W(d) (image size, CV_32FC1): Σ_i |r_i|/σ_i (in units of σ1) over the window (eq 4.13).
  void residual(double b1, double b2, PairWorker& wk, cv::Mat& w) const {
    spectra<true>(b1, b2, wk);
    wk.fft.inverse_unnormalised(wk.r1, wk.s1);
    wk.fft.inverse_unnormalised(wk.r2, wk.s2);  // σ1/σ2 and 1/sqrt(rows·cols) are already in
    // the window's mean of |r_1| + |r_2| in one pass over the two images (the sum never stored)
    const cv::Mat r1 = wk.s1(roi_), r2 = wk.s2(roi_);
    w.create(roi_.size(), CV_32F);
    box_means({{BoxTerm::Kind::abs_sum, &r1, &r2}}, s_.window_px,
              [&](int y, int x0, int x1, const float* const* means) {
                std::memcpy(w.ptr<float>(y) + x0, means[0],
                            static_cast<std::size_t>(x1 - x0) * sizeof(float));
              });
  }

  // f̂0 for one hypothesis (eq 4.3): a view of the worker's buffer, valid until its next use.
  cv::Mat deblurred(double b1, double b2, PairWorker& wk) const {
    spectra<false>(b1, b2, wk);
    wk.fft.inverse_unnormalised(wk.r1, wk.s1);
    return wk.s1(roi_);
  }

  cv::Size size() const { return roi_.size(); }

  // Image 2 read at x + t (registered2(x) = image2(x + t)), exact for any sub-pixel t: its spectrum
  // times e^{2πi(ξx·tx + ξy·ty)}. keep_base keeps the unshifted spectrum, so that later calls shift
  // from it rather than adding up (the shift search); without it the shift is applied in place once.
  void shift_image2(double tx, double ty, bool keep_base) {
    if (keep_base && f2_base_.empty()) f2_.copyTo(f2_base_);
    const cv::Mat& from = f2_base_.empty() ? f2_ : f2_base_;
    const int n = f2_.cols;
    std::vector<std::complex<double>> ex(n);
    for (int x = 0; x < n; ++x) ex[x] = std::polar(1.0, 2.0 * std::numbers::pi * tx * x / cols_);
    for (int y = 0; y < rows_; ++y) {
      const double fy = (y <= rows_ / 2 ? y : y - rows_) / static_cast<double>(rows_);
      const std::complex<double> ey = std::polar(1.0, 2.0 * std::numbers::pi * ty * fy);
      const float* src = from.ptr<float>(y);
      float* dst = f2_.ptr<float>(y);
      for (int x = 0; x < n; ++x) {
        const std::complex<double> v = std::complex<double>(src[2 * x], src[2 * x + 1]) * ex[x] * ey;
        dst[2 * x] = static_cast<float>(v.real());
        dst[2 * x + 1] = static_cast<float>(v.imag());
      }
    }
  }

  // Bytes held by the image spectra, the prior and the workers' buffers.
  std::size_t buffer_bytes() {
    auto bytes = [](const cv::Mat& m) { return m.total() * m.elemSize(); };
    std::size_t n = bytes(f1_) + bytes(f2_) + bytes(f2_base_) + bytes(inv_a_) + bytes(inv_a_image_);
    std::lock_guard<std::mutex> lock(workers_mutex_);
    for (const auto& w : workers_) n += bytes(w->r1) + bytes(w->r2) + bytes(w->s1) + bytes(w->s2);
    return n;
  }

 private:
  // kResiduals: wk.r1, wk.r2 ← (F̂0·K_i − F_i) scaled for the inverse FFT; otherwise wk.r1 ← F̂0.
  template <bool kResiduals>
  void spectra(double b1, double b2, PairWorker& wk) const {
    otf_->transform_columns(pattern_psf(t1_, b1), wk.cols1);
    otf_->transform_columns(pattern_psf(t2_, b2), wk.cols2);
    const float w1 = float(1.0 / (s_.sigma1 * s_.sigma1)), w2 = float(1.0 / (s_.sigma2 * s_.sigma2));
    // the spectra are per-pixel normalised: the unnormalised inverse needs 1/sqrt(rows·cols) more;
    // image 2's residual is weighted by σ1/σ2 (W in units of σ1)
    const float g1 = float(1.0 / std::sqrt(double(rows_) * cols_));
    const float g2 = float(g1 * s_.sigma1 / s_.sigma2);
    const int n = f1_.cols;
    // the residuals under the search's prior, the deblurred estimate under the image's
    const cv::Mat& inv_a = kResiduals || inv_a_image_.empty() ? inv_a_ : inv_a_image_;
    const WienerGains gains{w1, w2, g1, g2};
    auto spectra_row = [&](int y, const float* k1r, const float* k1i, const float* k2r, const float* k2i) {
      const WienerRow row{f1_.ptr<float>(y),   f2_.ptr<float>(y),  inv_a.ptr<float>(y), k1r, k1i, k2r, k2i,
                          wk.r1.ptr<float>(y), wk.r2.ptr<float>(y)};
      if constexpr (kResiduals)
        wiener_residual_row(n, row, gains);
      else
        wiener_estimate_row(n, row, gains);
    };
    // The OTF rows come in mirror pairs (y and −y share their products): k = [re, im, re(−y), im(−y)].
    float* k1 = wk.k1.data();
    float* k2 = wk.k2.data();
    for (int y = 0; y <= rows_ / 2; ++y) {
      otf_->row_pair(wk.cols1, y, k1, k1 + n, k1 + 2 * n, k1 + 3 * n);
      otf_->row_pair(wk.cols2, y, k2, k2 + n, k2 + 2 * n, k2 + 3 * n);
      spectra_row(y, k1, k1 + n, k2, k2 + n);
      const int mirror = otf_->mirror_row(y);
      if (mirror != y) spectra_row(mirror, k1 + 2 * n, k1 + 3 * n, k2 + 2 * n, k2 + 3 * n);
    }
  }

  cv::Mat t1_, t2_;
  PairDfdSettings s_;
  cv::Rect roi_;
  int rows_ = 0, cols_ = 0;
  std::unique_ptr<DirectOtf> otf_;
  cv::Mat f1_, f2_, f2_base_, inv_a_, inv_a_image_;
  std::optional<NaturalImagePrior> image_prior_;
  nlohmann::json prior_fit_report_;
  bool prior_fitted_ = false;
  std::mutex workers_mutex_;
  std::vector<std::unique_ptr<PairWorker>> workers_;
};

// Runs job(i, worker) for i = 0 … n−1 on `threads` threads (the caller's included), each with its
// own worker; the first exception is rethrown after all threads stop.
void run_parallel(PairEvaluator& ev, int threads, int n, const std::function<void(int, PairWorker&)>& job) {
  threads = std::clamp(threads, 1, std::max(1, n));
  std::atomic<int> next{0};
  std::mutex error_mutex;
  std::exception_ptr error;
  auto body = [&](int t) {
    try {
      PairWorker& wk = ev.worker(t);
      for (int i; (i = next.fetch_add(1)) < n;) job(i, wk);
    } catch (...) {
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
      next.store(n);
    }
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t) pool.emplace_back(body, t);
  body(0);
  for (auto& th : pool) th.join();
  if (error) std::rethrow_exception(error);
}

// lo, lo + step, … and hi itself.
std::vector<double> value_grid(double lo, double hi, double step) {
  std::vector<double> v;
  for (int i = 0; lo + i * step < hi - 1e-9; ++i) v.push_back(lo + i * step);
  v.push_back(hi);
  return v;
}

// The cost of one shift t of image 2: the mean over `inner` of min_d W(d, x; t). With `chosen`, each
// inner pixel's best hypothesis (CV_32SC1).
double shift_cost(PairEvaluator& ev, const std::vector<std::pair<double, double>>& blurs, cv::Point2d t,
                  const cv::Rect& inner, int threads, cv::Mat* chosen = nullptr) {
  ev.shift_image2(t.x, t.y, true);
  std::vector<cv::Mat> maps(blurs.size());
  run_parallel(ev, threads, static_cast<int>(blurs.size()),
               [&](int i, PairWorker& wk) { ev.residual(blurs[i].first, blurs[i].second, wk, maps[i]); });
  cv::Mat best = maps[0](inner).clone();
  cv::Mat index(inner.size(), CV_32SC1, cv::Scalar(0));
  for (std::size_t i = 1; i < maps.size(); ++i) {
    const cv::Mat lower = maps[i](inner) < best;
    maps[i](inner).copyTo(best, lower);
    index.setTo(static_cast<int>(i), lower);
  }
  if (chosen) *chosen = index;
  return cv::mean(best)[0];
}

// One level of the shift search: the crop reduced `scale` times, its hypotheses (blurs divided by
// the scale) and the pixels whose cost is averaged (away from the border, where the shift and the
// largest kernel read padding).
struct ShiftLevel {
  ShiftLevel(const cv::Mat& a, const cv::Mat& b, const cv::Mat& p1, const cv::Mat& p2, const BlurMap& blur_of,
             const PairDfdSettings& s, int scale, double kmax)
      : scale(scale) {
    for (double v : value_grid(s.value_min, s.value_max, s.coarse_step * scale)) {
      const auto [b1, b2] = blur_of(v);
      values.push_back(v);
      blurs.emplace_back(b1 / scale, b2 / scale);
    }
    const int range = static_cast<int>(std::ceil(s.shift_range_px / scale)) + 1;
    const int kernel = static_cast<int>(std::ceil(kmax / scale)) + 2;
    PairDfdSettings es = s;
    es.fit_prior = false;
    ev = std::make_unique<PairEvaluator>(a, b, p1, p2, kernel + range, es);
    const int border = std::min({range + kernel / 2 + s.window_px / 2, (a.cols - 16) / 2, (a.rows - 16) / 2});
    inner = cv::Rect(std::max(0, border), std::max(0, border), a.cols - 2 * std::max(0, border),
                     a.rows - 2 * std::max(0, border));
  }
  int scale;
  std::vector<double> values;
  std::vector<std::pair<double, double>> blurs;
  std::unique_ptr<PairEvaluator> ev;
  cv::Rect inner;
};

// The hypotheses (indices into `level.blurs`) that at least 0.5 % of the pixels chose, with their
// neighbours: the sub-pixel stages need only those.
std::vector<std::pair<double, double>> chosen_blurs(const ShiftLevel& level, const cv::Mat& chosen) {
  const int h = static_cast<int>(level.blurs.size());
  std::vector<long> votes(h, 0);
  for (int y = 0; y < chosen.rows; ++y)
    for (int x = 0; x < chosen.cols; ++x) ++votes[chosen.at<int>(y, x)];
  std::vector<char> keep(h, 0);
  for (int i = 0; i < h; ++i)
    if (votes[i] >= 0.005 * chosen.total())
      for (int j = std::max(0, i - 1); j <= std::min(h - 1, i + 1); ++j) keep[j] = 1;
  std::vector<std::pair<double, double>> out;
  for (int i = 0; i < h; ++i)
    if (keep[i]) out.push_back(level.blurs[i]);
  return out;
}

// The largest blur either image has over the value range (px).
double largest_blur(const BlurMap& blur_of, const PairDfdSettings& s) {
  double kmax = 0;
  for (double v : {s.value_min, s.value_max}) {
    const auto [a, b] = blur_of(v);
    kmax = std::max({kmax, std::abs(a), std::abs(b)});
  }
  return kmax;
}

// The pair's central crop, level 0, and its coarser levels: a[l], b[l] for l = 0 … levels.
struct ShiftPyramid {
  std::vector<cv::Mat> a, b;
  int levels = 0;
};

ShiftPyramid shift_pyramid(const cv::Mat& image1, const cv::Mat& image2, double shift_range_px) {
  // a central crop: the shift is global, and its cost is an average that a crop estimates well
  const cv::Rect crop((image1.cols - std::min(image1.cols, kShiftSearchSide)) / 2,
                      (image1.rows - std::min(image1.rows, kShiftSearchSide)) / 2,
                      std::min(image1.cols, kShiftSearchSide), std::min(image1.rows, kShiftSearchSide));
  ShiftPyramid p;
  // coarse levels (each halving the crop) until the range is ±2 px there, keeping ≥ 48 px
  while (shift_range_px / (1 << p.levels) > 2.0 && std::min(crop.width, crop.height) / (2 << p.levels) >= 48)
    ++p.levels;
  p.a = {image1(crop).clone()};
  p.b = {image2(crop).clone()};
  for (int l = 1; l <= p.levels; ++l) {
    p.a.emplace_back(), p.b.emplace_back();
    cv::pyrDown(p.a[l - 1], p.a[l]);
    cv::pyrDown(p.b[l - 1], p.b[l]);
  }
  return p;
}

// The search as it goes from level to level: the shift so far (full-size px), its cost, and the
// result's counts and test figures.
struct ShiftSearch {
  cv::Point2d t{0, 0};
  double best = std::numeric_limits<double>::infinity();
  PairShift out;
  // the full-size level's 3×3 integer costs around its centre (over every hypothesis), row-major
  std::array<double, 9> grid;
  cv::Point2d grid_centre{0, 0};
  bool grid_complete = false;
};

// The integer shifts of one level within `radius` of the shift so far (at the level's scale) and
// within the range. At full size (`full`) it also keeps the cost of no shift, and returns each
// inner pixel's hypothesis at the winner.
cv::Mat search_integer_shifts(const ShiftLevel& level, int radius, bool full, const PairDfdSettings& s,
                              ShiftSearch& st) {
  const cv::Point2d centre(std::round(st.t.x / level.scale), std::round(st.t.y / level.scale));
  st.best = std::numeric_limits<double>::infinity();
  st.grid.fill(std::numeric_limits<double>::quiet_NaN());
  st.grid_centre = centre;
  cv::Mat chosen;
  for (int dy = -radius; dy <= radius; ++dy)
    for (int dx = -radius; dx <= radius; ++dx) {
      const cv::Point2d c = centre + cv::Point2d(dx, dy);
      if (std::abs(c.x * level.scale) > s.shift_range_px + 0.5 ||
          std::abs(c.y * level.scale) > s.shift_range_px + 0.5)
        continue;
      cv::Mat ch;
      const double cost = shift_cost(*level.ev, level.blurs, c, level.inner, s.threads, full ? &ch : nullptr);
      st.out.evaluations += static_cast<int>(level.blurs.size());
      // the smaller shift wins a tie (a flat image has no shift to find)
      if (cost < st.best - 1e-12 ||
          (cost <= st.best + 1e-12 && std::hypot(c.x, c.y) * level.scale < std::hypot(st.t.x, st.t.y))) {
        st.best = cost;
        st.t = c * level.scale;
        chosen = ch;
      }
      if (full && dx == -centre.x && dy == -centre.y) st.out.cost_at_zero = cost;
      if (full && radius == 1) st.grid[static_cast<std::size_t>(3 * (dy + 1) + dx + 1)] = cost;
    }
  st.grid_complete = full && radius == 1 &&
                     std::all_of(st.grid.begin(), st.grid.end(), [](double c) { return std::isfinite(c); });
  return chosen;
}

// The minimum of the least-squares quadratic c(x, y) = a + b·x + c·y + d·x² + e·y² + f·x·y through a
// 3×3 grid of costs at x, y ∈ {−1, 0, 1}; nullopt unless the quadratic is convex and its minimum
// lies within ½ px of the centre.
std::optional<cv::Point2d> quadratic_minimum(const std::array<double, 9>& g) {
  // on the symmetric 3×3 grid the least-squares coefficients separate
  double sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0, mean = 0;
  for (int y = -1; y <= 1; ++y)
    for (int x = -1; x <= 1; ++x) {
      const double c = g[static_cast<std::size_t>(3 * (y + 1) + x + 1)];
      mean += c / 9.0, sx += x * c, sy += y * c, sxx += x * x * c, syy += y * y * c, sxy += x * y * c;
    }
  const double b = sx / 6.0, c = sy / 6.0, f = sxy / 4.0;
  const double d = (sxx - 6.0 * mean) / 2.0, e = (syy - 6.0 * mean) / 2.0;
  const double det = 4.0 * d * e - f * f;
  if (!(d > 0.0) || !(det > 0.0)) return std::nullopt;
  const cv::Point2d m((f * c - 2.0 * e * b) / det, (f * b - 2.0 * d * c) / det);
  if (!(std::abs(m.x) <= 0.5) || !(std::abs(m.y) <= 0.5)) return std::nullopt;
  return m;
}

// Sub-pixel: where the integer winner is the centre of a complete 3×3 of costs, the four ¼ px grid
// points around the minimum of the quadratic through them, costed over `blurs` (4 costs instead of
// 16); else, or when the fit has no minimum near the centre, the 8 neighbours of the shift at ½ px,
// then at ¼ px.
void step_subpixel(const ShiftLevel& level, const std::vector<std::pair<double, double>>& blurs,
                   const PairDfdSettings& s, ShiftSearch& st) {
  const std::optional<cv::Point2d> fit =
      st.grid_complete && st.t == st.grid_centre * level.scale ? quadratic_minimum(st.grid) : std::nullopt;
  if (fit) {
    st.out.subpixel = "quadratic";
    const cv::Point2d from = st.t;
    const double x0 = std::floor(fit->x * 4.0) / 4.0, y0 = std::floor(fit->y * 4.0) / 4.0;
    for (double y : {y0, y0 + 0.25})
      for (double x : {x0, x0 + 0.25}) {
        if (x == 0.0 && y == 0.0) continue;  // the integer winner, costed already
        const cv::Point2d c = from + cv::Point2d(x, y);
        const double cost = shift_cost(*level.ev, blurs, c, level.inner, s.threads);
        st.out.evaluations += static_cast<int>(blurs.size());
        if (cost < st.best) st.best = cost, st.t = c;
      }
    return;
  }
  st.out.subpixel = "steps";
  for (double step : {0.5, 0.25}) {
    const cv::Point2d from = st.t;
    for (int dy = -1; dy <= 1; ++dy)
      for (int dx = -1; dx <= 1; ++dx) {
        if (dx == 0 && dy == 0) continue;
        const cv::Point2d c = from + cv::Point2d(dx * step, dy * step);
        const double cost = shift_cost(*level.ev, blurs, c, level.inner, s.threads);
        st.out.evaluations += static_cast<int>(blurs.size());
        if (cost < st.best) st.best = cost, st.t = c;
      }
  }
}

// No more model than the pair needs: the shift's two parameters must pay for themselves by BIC.
// The residual is aggregated over window_px² boxes, so the cost map has about area / window_px²
// independent samples; with n of them the shift is kept when n·ln(c(0) / c(t)) > 2·ln n, both costs
// over the same hypotheses. (No shift found: gain 0.) `integer_t` and `integer_best` are the
// integer winner and its cost over `blurs`.
void test_shift_by_bic(const ShiftLevel& level, const std::vector<std::pair<double, double>>& blurs,
                       cv::Point2d integer_t, double integer_best, const PairDfdSettings& s,
                       ShiftSearch& st) {
  PairShift& out = st.out;
  out.samples = std::max(1.0, static_cast<double>(level.inner.area()) / (s.window_px * s.window_px));
  out.min_log_gain = 2.0 * std::log(out.samples) / out.samples;
  if (st.t.x == 0.0 && st.t.y == 0.0) return;
  double zero = integer_best;
  if (integer_t.x != 0.0 || integer_t.y != 0.0) {
    zero = shift_cost(*level.ev, blurs, {0, 0}, level.inner, s.threads);
    out.evaluations += static_cast<int>(blurs.size());
  }
  out.log_gain = st.best > 0 && zero > 0 ? std::log(zero / st.best) : 0.0;
  if (!(out.log_gain > out.min_log_gain)) {
    out.rejected = st.t;
    st.t = {0, 0};
    st.best = zero;
  }
}

// The full-size level after its integer search: no shift unless a searched one beats it, then the
// sub-pixel steps and the BIC test over the hypotheses the pixels chose.
void refine_at_full_size(const ShiftLevel& level, cv::Mat chosen, const PairDfdSettings& s, ShiftSearch& st) {
  if (!(st.out.cost_at_zero > 0)) {
    cv::Mat ch;
    st.out.cost_at_zero = shift_cost(*level.ev, level.blurs, {0, 0}, level.inner, s.threads, &ch);
    st.out.evaluations += static_cast<int>(level.blurs.size());
    // The coarse levels can lead the full-size window away from zero on a pair that needs no
    // shift: no shift is the answer unless a searched one beats it.
    if (st.out.cost_at_zero <= st.best) st.best = st.out.cost_at_zero, st.t = {0, 0}, chosen = ch;
  }
  const std::vector<std::pair<double, double>> refine_blurs = chosen_blurs(level, chosen);
  // The sub-pixel steps compare costs over the chosen hypotheses only: the integer winner is
  // re-costed over the same set, so a step wins by its shift, not by a smaller set.
  st.best = shift_cost(*level.ev, refine_blurs, st.t, level.inner, s.threads);
  st.out.evaluations += static_cast<int>(refine_blurs.size());
  const cv::Point2d integer_t = st.t;
  const double integer_best = st.best;
  step_subpixel(level, refine_blurs, s, st);
  test_shift_by_bic(level, refine_blurs, integer_t, integer_best, s, st);
}

}  // namespace

PairShift estimate_pair_shift(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                              const cv::Mat& pattern2, const BlurMap& blur_of, const PairDfdSettings& s) {
  if (image1.empty() || image1.type() != CV_32FC1 || image2.type() != CV_32FC1 ||
      image1.size() != image2.size())
    throw PipelineError("frames", "the pair's registration needs two grey float images of one size");
  if (!(s.shift_range_px >= 0) || !(s.shift_range_px <= 64))
    throw PipelineError("params.register_range_px", "params.register_range_px must be in [0, 64] px");
  const double kmax = largest_blur(blur_of, s);
  const ShiftPyramid pyramid = shift_pyramid(image1, image2, s.shift_range_px);
  const int levels = pyramid.levels;
  ShiftSearch st;
  for (int l = levels; l >= 0; --l) {
    const ShiftLevel level(pyramid.a[l], pyramid.b[l], pattern1, pattern2, blur_of, s, 1 << l, kmax);
    const int radius = l == levels ? static_cast<int>(std::ceil(s.shift_range_px / level.scale)) : 1;
    cv::Mat chosen = search_integer_shifts(level, radius, l == 0, s, st);
    if (l == 0) refine_at_full_size(level, chosen, s, st);
  }
  st.out.shift = st.t;
  st.out.cost = st.best;
  st.out.levels = levels + 1;
  return st.out;
}

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

// 1. Registration and brightness: image 2 scaled to image 1's mean and, with register_pair, the
// translation common to all depths (estimate_pair_shift). Returns image 2 before the shift (the
// evaluator shifts its spectrum exactly); out.registered2 is the shifted copy for the caller.
cv::Mat register_image2(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                        const cv::Mat& pattern2, const BlurMap& blur_of, const PairDfdSettings& s,
                        std::optional<PairShift>& shift, PairDfdResult& out) {
  cv::Mat moving = large_mat(image2.rows, image2.cols, CV_32FC1);
  image2.copyTo(moving);
  if (s.match_brightness) {
    const double m1 = cv::mean(image1)[0], m2 = cv::mean(moving)[0];
    if (m2 > 0) moving *= m1 / m2;
    out.report["brightness_scale_2"] = m2 > 0 ? m1 / m2 : 1.0;
  }
  out.affine = cv::Mat::eye(2, 3, CV_32F);
  if (s.register_pair) {
    shift = estimate_pair_shift(image1, moving, pattern1, pattern2, blur_of, s);
    out.affine.at<float>(0, 2) = static_cast<float>(shift->shift.x);
    out.affine.at<float>(1, 2) = static_cast<float>(shift->shift.y);
    out.report["registration"] = {
        {"method", "translation minimising the mean of min_d W(d, x; t), estimated with depth"},
        {"shift_px", {shift->shift.x, shift->shift.y}},
        {"cost", shift->cost},
        {"cost_at_zero", shift->cost_at_zero},
        {"range_px", s.shift_range_px},
        {"levels", shift->levels},
        {"hypothesis_evaluations", shift->evaluations},
        {"subpixel", shift->subpixel},
        {"decision",
         {{"rule", "keep the best shift when n·ln(cost(0)/cost(t)) > 2·ln n, n = searched area / window_px²"},
          {"samples", shift->samples},
          {"log_gain", shift->log_gain},
          {"min_log_gain", shift->min_log_gain},
          {"kept", shift->shift != cv::Point2d(0, 0)}}}};
    if (shift->rejected)
      out.report["registration"]["decision"]["rejected_shift_px"] = {shift->rejected->x, shift->rejected->y};
  } else {
    out.report["registration"] = {{"method", "none"}};
  }
  if (shift) {  // the evaluator shifts the spectrum exactly; this copy is for the caller to look at
    cv::Mat shifted = large_mat(moving.rows, moving.cols, CV_32FC1);
    cv::warpAffine(moving, shifted, out.affine, moving.size(), cv::INTER_CUBIC | cv::WARP_INVERSE_MAP,
                   cv::BORDER_REFLECT);
    out.registered2 = shifted;
  } else {
    out.registered2 = moving;
  }
  return moving;
}

// 2. The coarse hypotheses over the scene's range, and the evaluator set up for them (its padding
// from the largest blur, the prior's fit band from the most blurred PSF of each image). With
// auto_step the coarse values come from the pair's criterion at the run's noise and the
// evaluator's prior (fitted or fixed), so after the evaluator is made.
struct Setup {
  std::set<double> coarse;
  std::unique_ptr<PairEvaluator> ev;
  std::optional<HypothesisSpacing> spacing;
};

// The fixed grid: value_min, value_min + coarse_step, … and value_max itself.
std::set<double> fixed_coarse(const PairDfdSettings& s) {
  std::set<double> coarse;
  const int n_coarse =
      std::max(1, static_cast<int>(std::floor((s.value_max - s.value_min) / s.coarse_step + 1e-9)) + 1);
  for (int i = 0; i < n_coarse; ++i) coarse.insert(s.value_min + i * s.coarse_step);
  if (*coarse.rbegin() < s.value_max - 1e-9) coarse.insert(s.value_max);
  return coarse;
}

Setup set_up(const cv::Mat& image1, const cv::Mat& moving, const cv::Mat& pattern1, const cv::Mat& pattern2,
             const BlurMap& blur_of, const PairDfdSettings& s, const std::optional<PairShift>& shift) {
  Setup setup;
  double kmax = 0, b1max = 0, b2max = 0;  // each image's largest blur (signed) over the range
  for (double v : {s.value_min, s.value_max}) {
    const auto [a, b] = blur_of(v);
    kmax = std::max({kmax, std::abs(a), std::abs(b)});
    if (std::abs(a) > std::abs(b1max)) b1max = a;
    if (std::abs(b) > std::abs(b2max)) b2max = b;
  }
  double band1 = 0.4, band2 = 0.4;
  if (s.fit_prior) {
    band1 = flat_otf_frequency(pattern_psf(pattern1, b1max));
    band2 = flat_otf_frequency(pattern_psf(pattern2, b2max));
  }
  const int shift_margin =
      shift ? static_cast<int>(std::ceil(std::max(std::abs(shift->shift.x), std::abs(shift->shift.y)))) : 0;
  setup.ev =
      std::make_unique<PairEvaluator>(image1, moving, pattern1, pattern2,
                                      static_cast<int>(std::ceil(kmax)) + 2 + shift_margin, s, band1, band2);
  if (shift) setup.ev->shift_image2(shift->shift.x, shift->shift.y, false);
  if (s.auto_step) {
    setup.spacing = choose_hypothesis_spacing(pattern1, pattern2, blur_of, s, setup.ev->prior());
    setup.coarse.insert(setup.spacing->values.begin(), setup.spacing->values.end());
  } else {
    setup.coarse = fixed_coarse(s);
  }
  return setup;
}

// The fine hypotheses around the coarse values enough pixels chose (coarse-to-fine), within the
// range and the hypothesis budget: ±k·fine_step < coarse_step on the fixed grid; with auto_step,
// whose steps vary, each side's gap evenly divided at about fine_step.
// Each pixel's lowest map in one row (the first of equal minima): its position in `rows` into
// `index`, its value's bits into `best`. W ≥ 0, so the maps' values compare as their bit patterns do
// as signed integers: the running arg-min is branch-free and vectorised (float compares are not,
// under GCC's trapping-math default).
void row_argmin(const std::vector<const float*>& rows, int cols, std::int32_t* best, int* index) {
  for (int x = 0; x < cols; ++x) best[x] = std::bit_cast<std::int32_t>(rows[0][x]), index[x] = 0;
  for (std::size_t i = 1; i < rows.size(); ++i) {
    const float* r = rows[i];
    const int k = static_cast<int>(i);
    for (int x = 0; x < cols; ++x) {
      const std::int32_t v = std::bit_cast<std::int32_t>(r[x]);
      const bool lower = v < best[x];
      best[x] = lower ? v : best[x];
      index[x] = lower ? k : index[x];
    }
  }
}

// How many pixels each map is the lowest at (row_argmin), on the cores in bands of rows.
std::vector<long> lowest_counts(const std::vector<const cv::Mat*>& maps, cv::Size size) {
  const std::size_t n = maps.size();
  std::vector<long> counts(n, 0);
  std::mutex counts_mutex;
  cv::parallel_for_(cv::Range(0, size.height), [&](const cv::Range& range) {
    std::vector<long> local(n, 0);
    std::vector<std::int32_t> best(static_cast<std::size_t>(size.width));
    std::vector<int> index(static_cast<std::size_t>(size.width));
    std::vector<const float*> rows(n);
    for (int y = range.start; y < range.end; ++y) {
      for (std::size_t i = 0; i < n; ++i) rows[i] = maps[i]->ptr<float>(y);
      row_argmin(rows, size.width, best.data(), index.data());
      for (int x = 0; x < size.width; ++x) ++local[static_cast<std::size_t>(index[x])];
    }
    std::lock_guard<std::mutex> lock(counts_mutex);
    for (std::size_t i = 0; i < n; ++i) counts[i] += local[i];
  });
  return counts;
}

std::vector<double> fine_hypotheses(const std::map<double, cv::Mat>& wmaps, cv::Size size,
                                    const PairDfdSettings& s, int budget) {
  // each pixel's best coarse value (the first of equal minima, in ascending order)
  std::vector<double> coarse_vals;
  std::vector<const cv::Mat*> coarse_maps;
  for (const auto& [v, m] : wmaps) coarse_vals.push_back(v), coarse_maps.push_back(&m);
  const std::vector<long> counts = lowest_counts(coarse_maps, size);
  std::vector<std::pair<long, double>> ranked;
  for (std::size_t i = 0; i < counts.size(); ++i)
    if (counts[i] > 0) ranked.emplace_back(counts[i], coarse_vals[i]);
  std::sort(ranked.rbegin(), ranked.rend());
  const long min_votes = static_cast<long>(0.002 * size.area());
  std::vector<double> known(coarse_vals), fine;
  auto add = [&](double cand) {
    if (cand < s.value_min - 1e-9 || cand > s.value_max + 1e-9) return;
    const bool is_known =
        std::any_of(known.begin(), known.end(), [&](double k) { return std::abs(k - cand) < 1e-6; });
    if (is_known || static_cast<int>(known.size()) >= budget) return;
    known.push_back(cand);
    fine.push_back(cand);
  };
  for (const auto& [n, v] : ranked) {
    if (n < min_votes) break;
    if (!s.auto_step) {
      for (double f = s.fine_step; f < s.coarse_step - 1e-9; f += s.fine_step)
        for (double cand : {v - f, v + f}) add(cand);
      continue;
    }
    // each side's gap to the neighbouring coarse value cut into round(gap / fine_step) equal
    // parts, so the refined grid stays locally even (no value a sliver from a coarse one)
    const auto at = std::lower_bound(coarse_vals.begin(), coarse_vals.end(), v);
    const double gap_lo = at == coarse_vals.begin() ? 0.0 : v - *(at - 1);
    const double gap_hi = at + 1 == coarse_vals.end() ? 0.0 : *(at + 1) - v;
    const int parts_lo = std::max(1, static_cast<int>(std::lround(gap_lo / s.fine_step)));
    const int parts_hi = std::max(1, static_cast<int>(std::lround(gap_hi / s.fine_step)));
    for (int k = 1; k < std::max(parts_lo, parts_hi); ++k) {
      if (k < parts_lo) add(v - gap_lo * k / parts_lo);
      if (k < parts_hi) add(v + gap_hi * k / parts_hi);
    }
  }
  return fine;
}

// 3. W(d) for every hypothesis, coarse then fine; the maps by value. Hypotheses run in parallel,
// one worker (FFT plans + buffers) per thread: better on two cores than threading each FFT, whose
// passes are too short to share well. Throws Cancelled after a pass when `cancel` is set.
std::map<double, cv::Mat> evaluate_hypotheses(PairEvaluator& ev, const std::set<double>& coarse,
                                              const BlurMap& blur_of, const PairDfdSettings& s,
                                              const std::function<void(double)>& progress,
                                              const std::atomic<bool>* cancel, int& added) {
  std::map<double, cv::Mat> wmaps;
  const int budget = std::max<int>(s.max_hypotheses, static_cast<int>(coarse.size()));
  int done = 0;
  std::mutex progress_mutex;
  auto run = [&](const std::vector<double>& values) {
    std::vector<std::pair<double, double>> blurs;
    for (double v : values) blurs.push_back(blur_of(v));
    std::vector<cv::Mat> maps(values.size());
    for (cv::Mat& m : maps) m.allocator = large_buffer_allocator();  // 5 MB each, touched once
    run_parallel(ev, s.threads, static_cast<int>(values.size()), [&](int i, PairWorker& wk) {
      if (cancel && cancel->load()) return;
      ev.residual(blurs[i].first, blurs[i].second, wk, maps[i]);
      std::lock_guard<std::mutex> lock(progress_mutex);
      ++done;
      if (progress) progress(std::min(0.95, double(done) / budget));
    });
    for (std::size_t i = 0; i < values.size(); ++i)
      if (!maps[i].empty()) wmaps[values[i]] = maps[i];
  };
  run(std::vector<double>(coarse.begin(), coarse.end()));
  throw_if_cancelled(cancel, "the coded pair run");
  added = 0;
  if ((s.auto_step || s.fine_step < s.coarse_step) && !wmaps.empty()) {
    const std::vector<double> fine = fine_hypotheses(wmaps, ev.size(), s, budget);
    run(fine);
    added = static_cast<int>(fine.size());
    throw_if_cancelled(cancel, "the coded pair run");
  }
  return wmaps;
}

// 4. Per pixel: the arg-min over the hypotheses, a cubic refinement over d−2 … d+2 and the
// confidence against the runner-up outside that window. `chosen` gets each pixel's hypothesis.
void pick_per_pixel(const std::map<double, cv::Mat>& wmaps, cv::Size size, PairDfdResult& out,
                    cv::Mat& chosen) {
  std::vector<double> vals;
  std::vector<const cv::Mat*> maps;
  for (const auto& [v, m] : wmaps) vals.push_back(v), maps.push_back(&m);
  out.hypotheses = vals;
  const int h = static_cast<int>(vals.size());
  out.value = large_mat(size.height, size.width, CV_32FC1);
  out.confidence = large_mat(size.height, size.width, CV_32FC1);
  chosen = large_mat(size.height, size.width, CV_32SC1);  // each pixel's best hypothesis
  // the cubic through d−2 … d+2 depends only on which hypothesis won: one fit per index
  std::vector<CubicFit> fits;
  for (int bi = 0; bi < h; ++bi) {
    const int lo = std::max(0, bi - 2), hi = std::min(h - 1, bi + 2);
    fits.emplace_back(&vals[lo], hi - lo + 1);
  }
  if (h == 0) {
    out.value.setTo(std::numeric_limits<float>::quiet_NaN());
    out.confidence.setTo(0.0f);
    chosen.setTo(-1);
  } else {
    // W ≥ 0 (box-filtered absolute values), so the order of the values is the order of their bit
    // patterns as signed integers: the argmin and runner-up passes compare integers, which keeps
    // them branch-free and vectorised (float compares are not, under GCC's trapping-math default).
    const std::int32_t inf_bits = std::bit_cast<std::int32_t>(std::numeric_limits<float>::infinity());
    cv::parallel_for_(cv::Range(0, out.value.rows), [&](const cv::Range& range) {
      const int cols = out.value.cols;
      std::vector<std::int32_t> best(cols), runner(cols);
      std::vector<const float*> rows(h);
      for (int y = range.start; y < range.end; ++y) {
        for (int i = 0; i < h; ++i) rows[i] = maps[i]->ptr<float>(y);
        float* value = out.value.ptr<float>(y);
        float* confidence = out.confidence.ptr<float>(y);
        int* index = chosen.ptr<int>(y);
        row_argmin(rows, cols, best.data(), index);  // each pixel's best hypothesis
        // the runner-up: the lowest W outside d−2 … d+2
        std::fill(runner.begin(), runner.end(), inf_bits);
        for (int i = 0; i < h; ++i) {
          const float* r = rows[i];
          for (int x = 0; x < cols; ++x) {
            const std::int32_t v = std::bit_cast<std::int32_t>(r[x]);
            const bool take = (i < index[x] - 2 || i > index[x] + 2) && v < runner[x];
            runner[x] = take ? v : runner[x];
          }
        }
        // cubic refinement and confidence per pixel
        for (int x = 0; x < cols; ++x) {
          const int bi = index[x];
          const int lo = std::max(0, bi - 2), hi = std::min(h - 1, bi + 2);
          double refined = vals[bi];
          if (hi - lo + 1 >= 4) {
            double window[5];
            for (int i = lo; i <= hi; ++i) window[i - lo] = rows[i][x];
            refined = fits[bi].minimum(window, vals[std::max(0, bi - 1)], vals[std::min(h - 1, bi + 1)]);
          }
          value[x] = static_cast<float>(refined);
          const float second = std::bit_cast<float>(runner[x]);
          const double conf = std::isfinite(second) && second > 0 ? 1.0 - double(rows[bi][x]) / second : 0.0;
          confidence[x] = static_cast<float>(std::clamp(conf, 0.0, 1.0));
        }
      }
    });
  }
}

// 5. All-in-focus (eq 4.14): f̂0 of each pixel's hypothesis, transformed back only for the
// hypotheses some pixel chose. Returns how many were transformed.
int compose_allfocus(PairEvaluator& ev, const cv::Mat& chosen, const BlurMap& blur_of,
                     const PairDfdSettings& s, PairDfdResult& out) {
  const std::vector<double>& vals = out.hypotheses;
  const int h = static_cast<int>(vals.size());
  std::vector<char> used(h, 0);
  for (int y = 0; y < chosen.rows; ++y) {
    const int* index = chosen.ptr<int>(y);
    for (int x = 0; x < chosen.cols; ++x)
      if (index[x] >= 0) used[index[x]] = 1;
  }
  std::vector<int> to_transform;
  for (int i = 0; i < h; ++i)
    if (used[i]) to_transform.push_back(i);
  std::vector<std::pair<double, double>> blurs;
  for (int i : to_transform) blurs.push_back(blur_of(vals[i]));
  out.allfocus = large_mat(ev.size().height, ev.size().width, CV_32FC1);
  out.allfocus.setTo(0.0f);
  run_parallel(ev, s.threads, static_cast<int>(to_transform.size()), [&](int j, PairWorker& wk) {
    const int i = to_transform[j];
    const cv::Mat f0 = ev.deblurred(blurs[j].first, blurs[j].second, wk);
    for (int y = 0; y < chosen.rows; ++y) {  // the pixels of distinct hypotheses are disjoint
      const int* index = chosen.ptr<int>(y);
      const float* src = f0.ptr<float>(y);
      float* dst = out.allfocus.ptr<float>(y);
      for (int x = 0; x < chosen.cols; ++x)
        if (index[x] == i) dst[x] = src[x];
    }
  });
  return static_cast<int>(to_transform.size());
}

}  // namespace

std::vector<cv::Mat> residual_maps(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                                   const cv::Mat& pattern2, const BlurMap& blur_of, const PairDfdSettings& s,
                                   const std::vector<double>& values) {
  if (image1.empty() || image1.type() != CV_32FC1 || image2.type() != CV_32FC1 ||
      image1.size() != image2.size())
    throw PipelineError("frames", "pair DFD needs two grey float images of one size");
  double kmax = 0;
  for (double v : values) {
    const auto [a, b] = blur_of(v);
    kmax = std::max({kmax, std::abs(a), std::abs(b)});
  }
  PairEvaluator ev(image1, image2, pattern1, pattern2, static_cast<int>(std::ceil(kmax)) + 2, s);
  std::vector<cv::Mat> maps(values.size());
  for (std::size_t i = 0; i < values.size(); ++i) {
    const auto [b1, b2] = blur_of(values[i]);
    ev.residual(b1, b2, ev.worker(0), maps[i]);
    maps[i] = maps[i].clone();
  }
  return maps;
}

PairDfdResult pair_dfd(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                       const cv::Mat& pattern2, const BlurMap& blur_of, const PairDfdSettings& s,
                       const std::function<void(double)>& progress, const std::atomic<bool>* cancel) {
  if (image1.empty() || image1.type() != CV_32FC1 || image2.type() != CV_32FC1 ||
      image1.size() != image2.size())
    throw PipelineError("frames", "pair DFD needs two grey float images of one size");
  if (!(s.value_max >= s.value_min) || !(s.coarse_step > 0) || !(s.fine_step > 0))
    throw PipelineError("params.blur_range", "pair DFD needs blur_range MIN ≤ MAX and steps > 0");
  if (s.window_px < 1 || s.window_px % 2 == 0)
    throw PipelineError("params.window_px", "params.window_px must be odd and ≥ 1");
  const auto t0 = Clock::now();
  PairDfdResult out;
  nlohmann::json timing;
  std::optional<PairShift> shift;
  const cv::Mat moving = register_image2(image1, image2, pattern1, pattern2, blur_of, s, shift, out);
  timing["register_s"] = seconds_since(t0);
  Setup setup = set_up(image1, moving, pattern1, pattern2, blur_of, s, shift);
  PairEvaluator& ev = *setup.ev;
  out.prior = ev.prior();
  out.image_prior = ev.image_prior();
  out.prior_fitted = ev.prior_fitted();
  if (s.fit_prior) out.report["prior_fit"] = ev.prior_fit_report();
  timing["setup_s"] = seconds_since(t0) - timing["register_s"].get<double>();
  const auto t1 = Clock::now();
  int added = 0;
  const std::map<double, cv::Mat> wmaps =
      evaluate_hypotheses(ev, setup.coarse, blur_of, s, progress, cancel, added);
  timing["hypotheses_s"] = seconds_since(t1);
  const auto t2 = Clock::now();
  cv::Mat chosen;
  pick_per_pixel(wmaps, ev.size(), out, chosen);
  scale_confidence_by_spread(out.confidence, out.value, s.window_px, s.confidence_spread,
                             "params.confidence_spread");
  const int h = static_cast<int>(out.hypotheses.size());
  timing["refine_s"] = seconds_since(t2);
  const auto t3 = Clock::now();
  timing["allfocus_hypotheses"] = compose_allfocus(ev, chosen, blur_of, s, out);
  timing["allfocus_s"] = seconds_since(t3);
  timing["total_s"] = seconds_since(t0);
  out.coarse.assign(setup.coarse.begin(), setup.coarse.end());
  out.report["hypotheses"] = {
      {"coarse", setup.coarse.size()},
      {"fine_added", added},
      {"used", h},
      {"range", {s.value_min, s.value_max}},
      {"coarse_step", s.auto_step ? nlohmann::json("auto") : nlohmann::json(s.coarse_step)},
      {"fine_step", s.fine_step},
      {"why", s.auto_step
                  ? "the coarse steps are what the pair resolves at the run's noise and prior "
                    "(spacing); fine steps only where pixels chose"
                  : "only the scene's range is sampled at coarse_step; fine steps only where pixels chose"}};
  if (setup.spacing) {
    out.report["hypotheses"]["spacing"] = setup.spacing->to_json();
    timing["spacing_s"] = setup.spacing->seconds;
  }
  out.report["window_px"] = s.window_px;
  out.report["confidence_spread_px"] = s.confidence_spread;
  out.report["sigma"] = {s.sigma1, s.sigma2};
  out.report["timing"] = timing;
  // hypothesis maps, spectra and work buffers, and the four per-pixel outputs
  out.report["memory_bytes_per_pixel"] =
      4.0 * (h + 4) + static_cast<double>(ev.buffer_bytes()) / static_cast<double>(ev.size().area());
  if (progress) progress(1.0);
  return out;
}

}  // namespace psfcam::pipeline::coded
