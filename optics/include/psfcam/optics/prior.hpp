#pragma once

// The natural-image prior A(ξ) = E|F0(ξ)|² of the Wiener filters (eq 3.9–3.12, 4.3): a power law
// A(ξ) = scale · |ξ|^−α. Pure math, no I/O.
//
// Units (see optics/README.md): |ξ| in cycles per pixel; A normalised per pixel, A = E|DFT(f0)|² / n for
// an n-pixel image of range 0..1 and cv::dft's unscaled transform, so σ²/A compares directly with
// the per-pixel noise variance σ² (white noise of std σ has E|DFT|²/n = σ²).

#include <opencv2/core.hpp>
#include <optional>
#include <vector>

namespace psfcam::optics {

struct PowerLawPrior {
  // α = 2: the 1/f amplitude law of natural images (power ∝ |ξ|^−2), the form docs/methods.md's criteria
  // assume. (The thesis's ch. 4 reports 1.4 for the exponent of its M-scaling law, eq 4.11 —
  // kThesisScalingAlpha — a different quantity.)
  double alpha = 2.0;
  // Scale at |ξ| = 1 cycle/px. 1e-3 gives a 1024² image of std ≈ 0.2 (range 0..1) under α = 2:
  // Σ_ξ A/n ≈ scale·2π·ln(n^½/2) + … ≈ 40·scale.
  double scale = 1e-3;
};

inline constexpr double kThesisScalingAlpha = 1.4;

// A(ξ) on the DFT grid of `size` in cv::dft's layout (element (0,0) is the zero frequency, index k
// stands for frequency k/N for k <= N/2 and (k − N)/N above), CV_32F. The zero frequency has no
// finite power-law value; it gets A at |ξ| = 1/(2·max(rows, cols)), half the lowest grid frequency,
// which keeps σ²/A small there (the image mean passes the filters almost untouched).
cv::Mat prior_power_spectrum(cv::Size size, const PowerLawPrior& prior = {});

// Radial frequency |ξ| (cycles/px) of every element of a DFT grid of `size`, CV_32F, cv::dft layout.
cv::Mat dft_radial_frequency(cv::Size size);

struct PriorFit {
  PowerLawPrior prior;
  double rms_log_residual = 0;  // frequency-weighted RMS of the log-log fit residual (natural log)
  int bins_used = 0;
};

// A power spectrum averaged over logarithmic rings of |ξ| in [lo, hi) cycles/px: the data of a
// power-law fit. Bins are added one by one, so any layout (cv::dft's full spectrum, FFTW's half
// spectrum with its column multiplicities) can feed it; bins outside [lo, hi) are ignored.
class PowerSpectrumRings {
 public:
  // Throws std::invalid_argument unless 0 < lo < hi and rings >= 1.
  PowerSpectrumRings(double lo, double hi, int rings);
  // One frequency bin: its |ξ|, its per-pixel power and how many bins of the full spectrum it
  // stands for (2 for a half-spectrum column that has a mirror twin).
  void add(double radius, double power, double multiplicity = 1.0);
  int rings() const { return static_cast<int>(count_.size()); }
  double lo() const { return lo_; }
  double hi() const { return hi_; }
  double count(int ring) const { return count_[static_cast<std::size_t>(ring)]; }
  // Mean power and mean log |ξ| of a ring (NaN for an empty ring).
  double mean_power(int ring) const;
  double mean_log_frequency(int ring) const;

 private:
  double lo_, hi_, log_lo_, log_step_;
  std::vector<double> power_sum_, log_frequency_sum_, count_;
};

struct PowerLawFitOptions {
  // Per-pixel white-noise power (σ²) subtracted from every ring's mean power before the fit; rings
  // left with no power above it are not used.
  double noise_power = 0.0;
  // When set, α is held at this value and only the scale is fitted (a narrow band cannot pin α).
  std::optional<double> fixed_alpha;
};

// Weighted least squares of log(ring mean power − noise) against log |ξ|, each ring weighted by its
// number of frequencies (the variance of a ring's log mean power falls as 1/count): the slope gives
// −α, the intercept log scale. Throws std::invalid_argument with fewer than 3 usable rings (2 when
// α is fixed).
PriorFit fit_power_law(const PowerSpectrumRings& rings, const PowerLawFitOptions& options = {});

// Fits α and scale to a set of single-channel images (8U scaled by 1/255, 16U by 1/65535, float as
// is): each image minus its mean is Hann-windowed (so the image border does not add a spurious
// |ξ|^−2 cross), its power spectrum per pixel (normalised by the window's energy) is averaged in 24
// logarithmic rings between |ξ| = 2/min(rows, cols) and 0.4 cycles/px (above, sensor noise and
// aliasing dominate), over all images; least squares of log A against log |ξ| (each ring weighted by its
// number of frequencies) gives −α and log scale. Throws std::invalid_argument for no images, multi-channel or
// smaller than 16×16 images.
PriorFit fit_prior_exponent(const std::vector<cv::Mat>& images);

}  // namespace psfcam::optics
