#pragma once
// Aperture quality criteria (thesis ch. 3–4):
//  - ApertureCriterion: R(K, σ) = mean_ξ σ² / (|K_ξ|² + σ²/A_ξ), eq 3.15 divided by the number of
//    frequencies, i.e. the expected per-pixel squared error of Wiener deblurring (eq 3.12).
//    Lower is better.
//  - PairCriterion: M(K1, K2, d, d*) of eq 4.8 (noise-weighted form, docs/methods.md §3) and
//    R = min_{d ∈ D \ {d*}} M, D = {c·d*}, c ∈ {0.1, 0.15, …, 1.5} (eq 4.9). Larger is better.
// Both model the light an aperture passes (its open area, optional LCoS fill factor and contrast)
// through the noise model, and say which one they used.

#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/pipeline/coded/spectral.hpp"

namespace psfcam::pipeline::coded {

// How the noise of a normalised image (PSF sum 1) depends on the light t the aperture passes
// (t = mean effective transmittance, 1 = the fully open square frame at the same exposure):
//  same_sigma: σ_eff = σ for every aperture (the thesis's ch. 3 criterion; light ignored);
//  shot:       σ_eff = σ / sqrt(t) (photon noise dominates);
//  read:       σ_eff = σ / t (signal-independent sensor noise dominates).
// σ is always the noise std of an image taken through the fully open frame.
enum class NoiseModel { kSameSigma, kShot, kRead };
NoiseModel noise_model_from_string(const std::string& name);  // throws std::invalid_argument
std::string to_string(NoiseModel model);

// What the aperture device does to a pattern. contrast = 0: a photomask (closed = opaque, fill 1).
struct LightModel {
  double fill_factor = 1.0;
  double contrast = 0.0;
};
LightModel lcos_light_model();  // §3.4.2: fill factor 0.92, contrast 221:1
cv::Mat effective_transmittance(const cv::Mat& transmittance, const LightModel& light);

double effective_sigma(double sigma, double light_fraction, NoiseModel model);

struct CriterionSettings {
  double sigma = 0.005;   // noise std of the fully open frame, image range 0..1
  double blur_px = 26.0;  // evaluation blur size (pattern frame diameter on the sensor)
  int grid = 64;          // frequency grid (grid × grid)
  NaturalImagePrior prior;
  NoiseModel noise = NoiseModel::kSameSigma;
  LightModel light;
  nlohmann::json to_json() const;
};

// Single-aperture criterion, eq 3.15. One object per thread: it owns FFT plans and buffers.
class ApertureCriterion {
 public:
  explicit ApertureCriterion(const CriterionSettings& settings);
  ~ApertureCriterion();
  // R for a transmittance pattern of any grid size (area-correct PSF at settings.blur_px).
  double deblur_error(const cv::Mat& transmittance);
  // |K(ξ)|² along the horizontal frequency axis (0 … ½ cycle/pixel), for fig 3.3.
  std::vector<double> power_spectrum_slice(const cv::Mat& transmittance);
  const CriterionSettings& settings() const { return settings_; }

 private:
  struct Work;
  CriterionSettings settings_;
  std::unique_ptr<Work> work_;
};

struct PairSettings {
  double sigma = 0.005;   // the chapter's σ is lost in the text; 0.005 is our stated choice
  double blur_px = 15.0;  // d*, the blur size the pair is judged at (staircase max blur)
  int grid = 64;
  NaturalImagePrior prior;
  NoiseModel noise = NoiseModel::kShot;
  LightModel light;
  double c_min = 0.1, c_max = 1.5, c_step = 0.05;  // D = {c·d*}
  nlohmann::json to_json() const;
};

struct PairCurve {
  std::vector<double> c;              // hypothesis d = c·d* (c = 1 left out)
  std::vector<double> m;              // M(K1, K2, c·d*, d*), eq 4.8
  double score = 0.0;                 // min over the curve, eq 4.9
  double sigma1 = 0.0, sigma2 = 0.0;  // the effective noise used for each image
};

// M (eq 4.8, noise-weighted form) from the OTFs of both images at hypothesis d and at the truth
// d* (half spectra, DirectOtf layout), the inverse prior 1/A and the half spectrum's bin weights:
// σ·sqrt(mean_ξ A|K1ᵈK2^{d*} − K2ᵈK1^{d*}|² / (σ2²|K1ᵈ|² + σ1²|K2ᵈ|² + σ1²σ2²/A)), the zero frequency
// (1/A = 0 there) left out.
double pair_m(const cv::Mat& k1d, const cv::Mat& k2d, const cv::Mat& k1s, const cv::Mat& k2s,
              const cv::Mat& inv_a, const cv::Mat& weights, double s1, double s2, double sigma);

// Pair criterion, eq 4.8–4.9. One object per thread.
class PairCriterion {
 public:
  explicit PairCriterion(const PairSettings& settings);
  ~PairCriterion();
  double score(const cv::Mat& t1, const cv::Mat& t2);
  PairCurve curve(const cv::Mat& t1, const cv::Mat& t2);
  // Gaussian-aperture pairs have analytic OTFs: K(ξ) = exp(-2π²s²|ξ|²), s = PSF std in px at d*
  // for image 1 and s/ratio for image 2; light fractions passed explicitly.
  PairCurve gaussian_curve(double std1_px, double ratio, double light1, double light2);
  const PairSettings& settings() const { return settings_; }

 private:
  struct Work;
  PairSettings settings_;
  std::unique_ptr<Work> work_;
};

}  // namespace psfcam::pipeline::coded
