#pragma once
// The natural-image prior A(ξ) = scale·|ξ|^−α (eq 3.12, 4.3) fitted to the captured image itself
// instead of a fixed scale: a scene of low contrast (the staircase's wood texture, std 0.04 against
// the ≈ 0.2 the fixed scale 1e-3 stands for) otherwise gets a prior that over-trusts the data
// and a Wiener estimate that amplifies noise (docs/results/coded/staircase.md).
//
// The fit reads the padded, tapered frame's spectrum the runners already transform
// (pad_and_taper + RealFft2::forward), so it costs one pass over its lowest frequencies. A blurred
// image's power is E|F|² = A·|K|² + σ²: over the band where the OTF of the scene's largest blur
// stays close to 1, the noise-corrected power is A itself. The band's upper end comes from the
// PSF's second moments; below it the largest blur loses at most `loss` of the power, so the scale
// is low by at most that much (less where the scene is less blurred). α is fitted too when the data
// ask for it: the fit with α held (2, the 1/f law) and the fit with α free are compared by BIC over
// the rings, and the free exponent is kept only when it pays for its parameter, the band spans at
// least two octaves (a narrower one cannot pin a slope) and the exponent is a natural image's
// (1–3.5). Above the band the blur steepens the observed spectrum, so the band is not widened.

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "psfcam/pipeline/coded/spectral.hpp"

namespace psfcam::pipeline::coded {

// Whether the exponent is held at the α given or chosen between held and fitted by BIC.
enum class AlphaFit { kHeld, kByBic };
inline constexpr AlphaFit kAlphaFitByDefault = AlphaFit::kByBic;
inline constexpr double kMinFittedAlpha = 1.0, kMaxFittedAlpha = 3.5;
inline constexpr double kMinAlphaFitOctaves = 2.0;

// The held-against-free comparison of the exponent (AlphaFit::kByBic).
struct AlphaDecision {
  bool considered = false;  // asked for and the band wide enough with enough rings
  bool fitted = false;      // the free exponent was kept
  double held_alpha = 2.0;
  double free_alpha = 0;              // the free fit's exponent (when considered)
  double bic_held = 0, bic_free = 0;  // n·ln(mean squared log residual) + k·ln(n), n rings
  double band_octaves = 0;
  std::string why;
  nlohmann::json to_json() const;
};

struct ImagePriorFit {
  NaturalImagePrior prior;  // scale fitted, α held or fitted (alpha)
  NaturalImagePrior held;   // the fit with α held (= prior when the exponent was not fitted)
  AlphaDecision alpha;
  double band_lo = 0;  // fitted band, cycles/px
  double band_hi = 0;
  double flat_frequency = 0;  // the band_hi asked for (flat_otf_frequency of the largest blur)
  bool band_widened = false;  // the blur left less than an octave above band_lo; band_hi = 2·band_lo
  double noise_power = 0;     // σ² subtracted (per pixel of the image)
  int rings_used = 0;
  double rms_log_residual = 0;
  nlohmann::json to_json() const;
};

// |ξ| (cycles/px) up to which the direction-averaged |K(ξ)|² of `psf` stays above 1 − loss, from
// its second moments: |K|² ≈ 1 − 2π²|ξ|²·(var_x + var_y) for small |ξ| (the mean shift only
// changes K's phase). A disk of diameter b gives (2/π)·√loss / b; at loss = 0.25 its true |K|² at
// that frequency is 0.78. Infinite for a delta.
double flat_otf_frequency(const cv::Mat& psf, double loss = 0.25);

// Fits the prior's scale (and, with AlphaFit::kByBic, its exponent; `alpha` is the held value) to one image
// from the half spectrum of its padded, tapered frame: `spectrum` is RealFft2::forward of a rows×cols frame
// holding an image of `image_size`, `window_energy` the frame's Σw²/(rows·cols) (pad_and_taper), `sigma` the
// image's noise std. Eight logarithmic rings from 2/min(image side) to `band_hi` (at least twice that); each
// ring's mean power is divided by the window energy, σ² is subtracted and optics::fit_power_law fits the
// scale. Throws std::invalid_argument when fewer than two rings have power above the noise.
ImagePriorFit fit_prior_from_spectrum(const cv::Mat& spectrum, int rows, int cols, cv::Size image_size,
                                      double window_energy, double sigma, double band_hi, double alpha = 2.0,
                                      AlphaFit alpha_fit = AlphaFit::kHeld);

// The coded runners' `prior_scale` parameter: "auto" fits the scale to the image(s), a number in
// [1e-9, 1] fixes it (A at 1 cycle/px; 1e-3 suits images of std ≈ 0.2). Absent: kPriorFitByDefault.
// Throws PipelineError("params.prior_scale") for anything else.
inline constexpr bool kPriorFitByDefault = true;
// `prior_alpha`: "auto" (default) lets the fit choose the exponent by BIC (only with a fitted scale),
// a number in [0.5, 4] holds it. Throws PipelineError("params.prior_alpha") for anything else.
struct PriorChoice {
  bool fit = kPriorFitByDefault;
  double scale = NaturalImagePrior{}.scale;  // the fixed scale (also the fallback of a failed fit)
  AlphaFit alpha_fit = kAlphaFitByDefault;
  double alpha = NaturalImagePrior{}.alpha;  // the held exponent
};
PriorChoice prior_choice(const nlohmann::json& params);

// report.json's "prior": source ("fitted", "fixed", or "fixed: the fit failed"), the scale and α
// used, and the fit's details when there was one; with `image`, the all-in-focus image's own prior
// (image_scale, image_alpha) where it differs from the search's (the coded pair).
nlohmann::json prior_report(const PriorChoice& choice, const NaturalImagePrior& used, bool fitted,
                            const nlohmann::json& fit_details, const NaturalImagePrior* image = nullptr);

// report.json's model_order entry for the prior, from prior_report()'s output.
nlohmann::json prior_decision(const nlohmann::json& prior);

}  // namespace psfcam::pipeline::coded
