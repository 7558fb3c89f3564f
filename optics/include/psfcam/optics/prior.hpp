#pragma once

// The natural-image prior A(ξ) = E|F0(ξ)|² of the Wiener filters (eq 3.9–3.12, 4.3): a power law
// A(ξ) = scale · |ξ|^−α. Pure math, no I/O.
//
// Units (see optics/README.md): |ξ| in cycles per pixel; A normalised per pixel, A = E|DFT(f0)|² / n for
// an n-pixel image of range 0..1 and cv::dft's unscaled transform, so σ²/A compares directly with
// the per-pixel noise variance σ² (white noise of std σ has E|DFT|²/n = σ²).

#include <opencv2/core.hpp>

#include <vector>

namespace psfcam::optics {

struct PowerLawPrior {
  // α = 2: the 1/f amplitude law of natural images (power ∝ |ξ|^−2), the form METHODS.md's numerical
  // checks use. (The thesis's ch. 4 reports 1.4 for the exponent of its M-scaling law, eq 4.11 —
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

// Fits α and scale to a set of single-channel images (8U scaled by 1/255, 16U by 1/65535, float as
// is): each image minus its mean is Hann-windowed (so the image border does not add a spurious
// |ξ|^−2 cross), its power spectrum per pixel (normalised by the window's energy) is averaged in 24
// logarithmic rings between |ξ| = 2/min(rows, cols) and 0.4 cycles/px (above, sensor noise and
// aliasing dominate), over all images; least squares of log A against log |ξ| (each ring weighted by its number of frequencies)
// gives −α and log scale.
// Throws std::invalid_argument for no images, multi-channel or smaller than 16×16 images.
PriorFit fit_prior_exponent(const std::vector<cv::Mat>& images);

}  // namespace psfcam::optics
