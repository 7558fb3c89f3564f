#pragma once
// Defocus deblurring for coded apertures (thesis ch. 3): Wiener with the 1/f prior (eq 3.12,
// parameter-free given σ), and the baselines run through the same code path: Wiener with a scalar
// λ and FFT-based Richardson–Lucy. Images are CV_32FC1 in 0..1; PSFs are centred odd kernels with
// sum 1 in convolution orientation (image = sharp ⊗ psf; an asymmetric PSF is NOT flipped by the
// caller — the spectral conjugate K̄ does that).

#include <memory>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "psfcam/pipeline/coded/prior_fit.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"

namespace psfcam::pipeline::coded {

enum class DeblurMethod { kWienerPrior, kWienerScalar, kRichardsonLucy };
DeblurMethod deblur_method_from_string(const std::string& name);  // wiener, wiener_scalar, rl
std::string to_string(DeblurMethod method);

struct DeblurSettings {
  DeblurMethod method = DeblurMethod::kWienerPrior;
  double sigma = 0.005;  // image noise std (0..1 range)
  NaturalImagePrior prior;
  double lambda = 2e-3;  // scalar Wiener: |K|² + λ
  int rl_iterations = 30;
  int margin_px = -1;  // padding around the image; -1 = 2 × the largest kernel radius + 8
  int threads = 2;
  // Fit the prior's scale to the image (prior_fit.hpp) instead of using prior.scale; the band
  // ends at prior_fit_band_hi (cycles/px: flat_otf_frequency of the largest blur's PSF).
  bool fit_prior = false;
  double prior_fit_band_hi = 0.4;
  AlphaFit prior_alpha_fit = kAlphaFitByDefault;  // with fit_prior: exponent held or chosen by BIC
};

// Reflect-pads `image` by `margin` on every side to an FFT-friendly size and fades the padded band
// to the image mean with a raised-cosine taper, so the periodic FFT sees no edge step (untapered
// Wiener on a real photo rings from the borders inward). `roi` receives the image's place;
// `window_energy` the taper's Σw²/(rows·cols), the factor by which the frame's per-pixel power
// spectrum falls short of the image's (fit_prior_from_spectrum).
cv::Mat pad_and_taper(const cv::Mat& image, int margin, cv::Rect* roi, double* window_energy = nullptr);

// Holds one image's padded spectrum so many PSFs (depth hypotheses) reuse it.
class Deblurrer {
 public:
  Deblurrer(const cv::Mat& image, int max_kernel_px, const DeblurSettings& settings);
  ~Deblurrer();
  cv::Mat deblur(const cv::Mat& psf);
  // −log p(image | psf) under the Gaussian 1/f prior and white noise, per pixel, up to a
  // constant: mean_ξ |F|²/(g·A|K|² + σ²) + log(g·A|K|² + σ²), minimised over the prior's scale g.
  // The sharpness criterion of the blur search: the blur that best explains the image's spectrum.
  double neg_log_evidence(const cv::Mat& psf);
  const DeblurSettings& settings() const { return settings_; }
  // The prior in use (settings().prior, or the fitted one) and the fit, when there was one (with
  // fit_prior and an image too flat to fit, the fixed prior is kept and prior_fit() is empty).
  const NaturalImagePrior& prior() const { return settings_.prior; }
  const std::optional<ImagePriorFit>& prior_fit() const { return prior_fit_; }

 private:
  struct Work;
  DeblurSettings settings_;
  std::optional<ImagePriorFit> prior_fit_;
  std::unique_ptr<Work> work_;
};

cv::Mat deblur(const cv::Mat& image, const cv::Mat& psf, const DeblurSettings& settings);

struct BlurSearch {
  std::vector<double> blur_px;
  std::vector<double> energy;  // neg_log_evidence per hypothesis (lower = better)
  int best = -1;
  double best_blur_px = 0.0;
  cv::Mat deblurred;                       // at the best hypothesis
  NaturalImagePrior prior;                 // the prior used
  std::optional<ImagePriorFit> prior_fit;  // with DeblurSettings::fit_prior
};

// Depth searched over sampled blur sizes of one aperture pattern (signed px).
BlurSearch deblur_search(const cv::Mat& image, const cv::Mat& transmittance,
                         const std::vector<double>& blurs_px, const DeblurSettings& settings);

}  // namespace psfcam::pipeline::coded
