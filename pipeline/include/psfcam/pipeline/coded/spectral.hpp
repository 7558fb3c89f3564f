#pragma once
// Spectral building blocks shared by aperture evaluation, coded deblurring and coded-pair DFD:
// real 2-D FFTs (FFTW float, plans reused), pattern → PSF at a signed blur size, PSF → OTF, and the
// 1/f natural-image prior A(ξ).
//
// Spectra are half spectra in FFTW's r2c layout: rows × (cols/2 + 1) complex values, stored as
// CV_32FC2. All spectra are "per-pixel normalised": a spectrum is the unnormalised DFT divided by
// sqrt(rows·cols), so white noise of std σ has E|ζ(ξ)|² = σ² in every bin and A(ξ) is in the same
// units (see README_coded.md "Units").

#include "psfcam/optics/prior.hpp"

#include <opencv2/core.hpp>

#include <memory>

namespace psfcam::pipeline::coded {

// A real-to-complex / complex-to-real FFT of one size with its plans made once. Not thread-safe
// per object (each thread owns its own); creating one is (planning is serialised internally).
class RealFft2 {
 public:
  RealFft2(int rows, int cols, int threads = 1);
  ~RealFft2();
  RealFft2(const RealFft2&) = delete;
  RealFft2& operator=(const RealFft2&) = delete;

  int rows() const { return rows_; }
  int cols() const { return cols_; }
  int spectrum_cols() const { return cols_ / 2 + 1; }

  // image: CV_32FC1 rows×cols → spectrum CV_32FC2 rows×(cols/2+1), normalised by 1/sqrt(rows·cols).
  void forward(const cv::Mat& image, cv::Mat& spectrum);
  // spectrum → image (normalised so that inverse(forward(x)) == x).
  void inverse(const cv::Mat& spectrum, cv::Mat& image);

 private:
  struct Plans;
  int rows_;
  int cols_;
  std::unique_ptr<Plans> plans_;
};

// The defocus PSF of an aperture pattern at a signed blur size (METHODS.md "Optics": the pattern's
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
