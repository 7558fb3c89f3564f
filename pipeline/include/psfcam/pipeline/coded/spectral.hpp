#pragma once
// Spectral building blocks shared by aperture evaluation, coded deblurring and coded-pair DFD:
// real 2-D FFTs (FFTW float, plans reused), pattern → PSF at a signed blur size, PSF → OTF, and the
// 1/f natural-image prior A(ξ).
//
// Spectra are half spectra in FFTW's r2c layout: rows × (cols/2 + 1) complex values, stored as
// CV_32FC2. All spectra are "per-pixel normalised": a spectrum is the unnormalised DFT divided by
// sqrt(rows·cols), so white noise of std σ has E|ζ(ξ)|² = σ² in every bin and A(ξ) is in the same
// units (see README_coded.md "Units").

#include <memory>
#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/optics/prior.hpp"

namespace psfcam::pipeline::coded {

// How hard FFTW looks for a fast plan. kEstimate plans in microseconds with a heuristic; kMeasure
// times candidate algorithms once per size and thread count (1–1.5 s for a 1080×1350 pair of plans
// on the 2-core bench machine; a 0.25 s limit per plan gave plans 30 % slower there) and keeps the
// result as FFTW wisdom for the rest of the process, so later plans of that size are instant. Use
// kMeasure where one size is transformed many times (depth hypotheses). Wisdom is read from a file
// before the first measured plan and written back (atomically) after each new one, so later
// processes skip the measuring: PSFCAM_FFTW_WISDOM names the file (empty: no file), by default
// $XDG_CACHE_HOME/psfcam/fftw-wisdom or ~/.cache/psfcam/fftw-wisdom.
enum class FftPlanning { kEstimate, kMeasure };

// FFTW threads pay a hand-over per transform, and an estimated plan takes the threads it is given.
// Measured on the 2-core development machine (a VM): a 625×625 transform ran 9–16× slower on two
// threads than on one (the time in futex wake-ups), a 1.6 MP one 1.13× faster. So an estimated
// plan gets a second thread only with at least this many pixels for each.
constexpr long kMinFftPixelsPerThread = 600000;

// The transform size for an n-pixel side padded for an FFT: the smallest multiple of 16 ≥ n with
// no prime factor above 7. FFTW runs such sizes far faster than odd ones of the same area (its
// r2c halves the last side, and its fastest codelets are powers of two): on the 2-core
// development machine a 1125×1440 inverse took 5.6 ms against 2.9 ms for 1152×1440 and 1120×1440,
// and 512×675 1.3 ms against 0.52 ms for 512×672.
int fft_friendly_size(int n);

// A real-to-complex / complex-to-real FFT of one size with its plans made once. Not thread-safe
// per object (each thread owns its own); creating one is (planning is serialised internally).
class RealFft2 {
 public:
  RealFft2(int rows, int cols, int threads = 1, FftPlanning planning = FftPlanning::kEstimate);
  ~RealFft2();
  RealFft2(const RealFft2&) = delete;
  RealFft2& operator=(const RealFft2&) = delete;

  int rows() const { return rows_; }
  int cols() const { return cols_; }
  int spectrum_cols() const { return cols_ / 2 + 1; }
  // Threads the plans use: the requested number for measured plans (FFTW's measurement also tries
  // fewer), at most one per kMinFftPixelsPerThread pixels for estimated ones.
  int threads() const { return threads_; }

  // image: CV_32FC1 rows×cols → spectrum CV_32FC2 rows×(cols/2+1), normalised by 1/sqrt(rows·cols).
  void forward(const cv::Mat& image, cv::Mat& spectrum);
  // spectrum → image (normalised so that inverse(forward(x)) == x).
  void inverse(const cv::Mat& spectrum, cv::Mat& image);

  // The plain (unnormalised) transforms between caller-owned buffers, without copies: for hot
  // loops that fold the 1/sqrt(rows·cols) factors into their own arithmetic. Both arguments must
  // already have the right size and type (continuous cv::Mat allocations are aligned as FFTW
  // needs). inverse_unnormalised overwrites `spectrum` (FFTW's c2r uses it as scratch).
  void forward_unnormalised(const cv::Mat& image, cv::Mat& spectrum);
  void inverse_unnormalised(cv::Mat& spectrum, cv::Mat& image);

 private:
  struct Plans;
  int rows_;
  int cols_;
  int threads_;
  std::unique_ptr<Plans> plans_;
};

// The defocus PSF of an aperture pattern at a signed blur size (docs/methods.md §1: the pattern's
// full frame spans |blur_px| pixels; positive blur = behind the focal plane, pattern rotated 180°).
// Area-correct: each PSF pixel holds the integral of the transmittance over its footprint, so a
// pattern keeps its exact light and shape at any non-integer size. Odd square kernel, centre pixel
// = optical axis, sum 1. Delegates to optics::aperture_psf.
cv::Mat pattern_psf(const cv::Mat& transmittance, double blur_px);

// The separable area-sampling weights used by pattern_psf: W (k × n) with psf = W·P·Wᵀ before
// normalisation, where k is the kernel size. The same area sampling as optics::aperture_psf (a test
// checks they agree); used by the fast evaluators and the analytic gradients.
cv::Mat area_sampling_weights(int grid_n, double blur_px);

// OTF of a centred odd kernel on a rows×cols grid (kernel centre moved to pixel (0,0), wrapping),
// half spectrum, NOT divided by sqrt(rows·cols): a delta gives K = 1 everywhere.
cv::Mat psf_to_otf(const cv::Mat& psf, RealFft2& fft);

// OTFs of small centred kernels on a rows×cols grid by the direct DFT instead of an FFT of the
// zero-padded kernel: K(u, v) = Σ_y Σ_x psf(y, x)·exp(−2πi(u·(y−hy)/rows + v·(x−hx)/cols)). A k×k
// kernel costs k·(cols/2+1) complex products for the column pass and about (k/2)·(rows/2)·(cols/2+1)
// for the row pass (the ±(y−hy) terms share one twiddle, and rows ±u share every product), far
// less than a full-grid FFT while k is small; wrapping kernels need no special case (the exponent is
// periodic). The same values as psf_to_otf to float rounding (a test checks). Thread-safe after construction
// (const methods).
class DirectOtf {
 public:
  DirectOtf(int rows, int cols);
  int rows() const { return rows_; }
  int spectrum_cols() const { return cols_ / 2 + 1; }

  // The kernel transformed along x (folded by ±y, real and imaginary parts apart), the input of
  // row_pair(). `columns` is reused storage.
  void transform_columns(const cv::Mat& psf, cv::Mat& columns) const;
  // Spectrum rows u and its mirror (rows − u) mod rows together (cols/2+1 values each: real
  // parts to `re`, imaginary parts to `im`; the mirror's to `re_mirror`, `im_mirror`; four distinct
  // arrays). The two rows share every product: K(±u) = C ∓ i·D with C = G₀ + Σ cos φ·(G₊+G₋) and
  // D = Σ sin φ·(G₊−G₋), so a pair costs what one row did. Where the mirror is row u itself (u = 0,
  // and u = rows/2 for even rows) use the first row.
  void row_pair(const cv::Mat& columns, int u, float* re, float* im, float* re_mirror,
                float* im_mirror) const;
  // The mirror of row u, (rows − u) mod rows.
  int mirror_row(int u) const { return (rows_ - u) % rows_; }
  // The whole half-spectrum OTF (CV_32FC2 rows × (cols/2+1)), as psf_to_otf.
  cv::Mat otf(const cv::Mat& psf) const;

 private:
  int rows_, cols_;
  std::vector<float> row_cos_, row_sin_;  // cos, sin of 2π·m/rows, m = 0 … rows−1
  std::vector<float> col_cos_, col_sin_;  // of 2π·m/cols
};

// For large short-lived buffers (hypothesis maps, FFT work areas of 5–6 MB each, hundreds of MB
// per pair): image_buffer_allocator() (allocator.hpp), whose blocks are mapped with transparent
// huge pages where the kernel allows them, so touching them the first time costs one fault per
// 2 MB instead of one per 4 KB (on the 2-core bench machine 160 MB took 0.6 s to touch in 4 KB
// pages, 15 ms in huge pages), and are kept for reuse when freed. Set it on an empty cv::Mat
// before create() (or use large_mat); the Mat and its copies free through it.
cv::MatAllocator* large_buffer_allocator();
// An uninitialised rows×cols Mat of `type` from large_buffer_allocator().
cv::Mat large_mat(int rows, int cols, int type);

// The 1/f prior A(ξ) = scale·|ξ|^-α of optics/prior.hpp (ξ in cycles/pixel, per-pixel normalised
// power, the same units as these spectra).
using NaturalImagePrior = optics::PowerLawPrior;

// 1/A(ξ) on the half-spectrum grid (CV_32FC1 rows×(cols/2+1)); 0 at DC (the mean is always
// recoverable). Using the inverse keeps DC finite.
cv::Mat inverse_prior(int rows, int cols, const NaturalImagePrior& prior);

// Multiplicity of each half-spectrum column in the full spectrum (1 for DC/Nyquist, else 2), so
// sums over the half spectrum equal sums over all rows·cols frequencies.
cv::Mat half_spectrum_weights(int rows, int cols);

}  // namespace psfcam::pipeline::coded
