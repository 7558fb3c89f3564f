#pragma once
// Depth from defocus with an aperture pair (thesis §4.3–4.4): register the pair (a translation
// estimated jointly with depth, estimate_pair_shift),
// two-image Wiener deconvolution per depth hypothesis (eq 4.3, each image weighted by its own
// noise), residual W(d) = Σ_i |IFFT(F̂0·K_i − F_i)| aggregated over a local window (eq 4.12–4.13),
// U = argmin_d W(d), cubic sub-sample refinement over d−2 … d+2, all-in-focus image from the chosen
// F̂0 (eq 4.14), and a confidence from the energy curve (minimum vs the runner-up away from it),
// lowered where the chosen values spread over the window.
//
// The same code runs the thesis's baselines: a circular pair (different apertures, same focus)
// and two focal planes (same aperture, two focus settings) — a hypothesis is a scene value (blur
// of image 1, or anything monotonic in depth) that maps to one blur size per image.

#include <atomic>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "psfcam/pipeline/coded/prior_fit.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"

namespace psfcam::pipeline::coded {

struct PairDfdSettings {
  double sigma1 = 0.005;  // noise std of each normalised image (after light scaling)
  double sigma2 = 0.005;
  NaturalImagePrior prior;
  double value_min = 1.0;  // scene range of the hypothesis value (e.g. blur of image 1, px)
  double value_max = 15.0;
  double coarse_step = 1.0;  // first pass spacing (with auto_step: the registration's only)
  // The first pass spaced by what the pair resolves at this noise and prior
  // (choose_hypothesis_spacing, pair_spacing.hpp) instead of coarse_step: `coarse_step_px: "auto"`.
  bool auto_step = false;
  double fine_step = 0.5;  // added around the coarse minima that pixels actually chose
  // The hypothesis budget and the aggregation window, chosen on the independent suite
  // (docs/results/frontier/pair.md): with a 30-value budget a wide blur range spends it all on the
  // coarse pass and no fine value is added; a 21 px window rather than the thesis's 11 holds the
  // blur on more textured pixels. Both together: ±1 px 0.765 → 0.860 (median of 8 scenes), at
  // 1.1–1.4× the time; the fine pass adds values only where pixels chose, so simple scenes pay
  // little for the larger budget.
  int max_hypotheses = 60;
  int window_px = 21;  // local aggregation of the residual (box filter side)
  // W sums the residual over the window as if one value held across it; where the chosen values
  // spread inside the window (a depth edge, a steep slope) that model fails and the cost margin
  // overstates the evidence. The confidence is × exp(−(s/confidence_spread)²), s the value's
  // standard deviation over the window (scale_confidence_by_spread): 2 px, the width of the ±1 px
  // a pixel is right within.
  double confidence_spread = 2.0;
  // Register image 2 onto image 1 by the translation estimated with depth (estimate_pair_shift),
  // searched within ±shift_range_px per axis.
  bool register_pair = true;
  double shift_range_px = 8.0;
  bool match_brightness = true;  // scale image 2 to image 1's mean (apertures pass different light)
  int threads = 2;
  // Fit the prior's scale to the pair (prior_fit.hpp) instead of using prior.scale: each image is
  // fitted below the flat band of its largest blur over the hypothesis range, and the image with
  // the wider band (the less blurred one) gives the scale.
  bool fit_prior = false;
  // With fit_prior: the exponent held at prior.alpha or chosen by the fit's BIC (prior_fit.hpp).
  AlphaFit prior_alpha_fit = kAlphaFitByDefault;
};

// value → (blur of image 1, blur of image 2), signed px.
using BlurMap = std::function<std::pair<double, double>(double value)>;

struct PairDfdResult {
  cv::Mat value;                   // CV_32FC1: refined hypothesis value per pixel (NaN where undefined)
  cv::Mat allfocus;                // CV_32FC1, in image 1's brightness
  cv::Mat confidence;              // CV_32FC1 in [0,1]: (1 − W_min / W_runner-up) × the window's flatness
  cv::Mat registered2;             // image 2 after registration and brightness matching
  std::vector<double> hypotheses;  // values actually evaluated, ascending
  std::vector<double> coarse;      // the first pass's values (the fixed grid, or the auto spacing's)
  cv::Mat affine;  // 2×3 translation applied to image 2 (WARP_INVERSE_MAP; identity when not registered)
  NaturalImagePrior prior;        // the depth search's prior (settings.prior, or the fitted one, α held)
  NaturalImagePrior image_prior;  // the all-in-focus image's (α as the fit chose; prior_fit.hpp)
  bool prior_fitted = false;      // settings.fit_prior and at least one image could be fitted
  nlohmann::json report;          // with settings.fit_prior, "prior_fit": both images' fits and the one used
};

// Throws PipelineError naming the field for bad images or settings, and Cancelled when `cancel` is
// set (checked after each pass of hypotheses).
PairDfdResult pair_dfd(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                       const cv::Mat& pattern2, const BlurMap& blur_of, const PairDfdSettings& settings,
                       const std::function<void(double)>& progress = {},
                       const std::atomic<bool>* cancel = nullptr);

// W(d) (eq 4.13, in units of σ1; image size, CV_32FC1) for each of `values`, on the pair as given
// (no brightness matching or registration; settings.fit_prior is honoured): what pair_dfd compares
// per pixel, for checking the spacing rule (pair_spacing.hpp) against the residual's statistics.
std::vector<cv::Mat> residual_maps(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                                   const cv::Mat& pattern2, const BlurMap& blur_of,
                                   const PairDfdSettings& settings, const std::vector<double>& values);

// Same-focus pair (coded or circular): both images see blur size = the hypothesis value.
BlurMap same_focus_blur_map();

// Two focus settings (the thesis's "two focal planes" baseline: one aperture, image 1 focused at
// focus1_m and image 2 at focus2_m; the aperture may differ too). The hypothesis is image 1's signed
// blur; image 2's follows from the thin lens: b_i = (A/pitch)·(s_i/v − 1), A = f/N, s_i the
// lens–sensor distance focusing focus_i, v the point's image distance. With the sensor moving
// (lens fixed) this is affine, b2 = (s2/s1)·b1 + (A/pitch)·(s2/s1 − 1). With the lens moving
// (lens_moves) the lens is s1 − s2 farther from the scene for image 2, so the point's distance
// changes by that much between the images (≈ 0.1 px of blur at 0.8 m on the 50 mm staircase).
// Throws PipelineError ("rig.optics", "focus_distance_m") for non-positive lens parameters or focus
// distances.
BlurMap two_focus_blur_map(double focal_length_mm, double f_number, double pixel_pitch_um, double focus1_m,
                           double focus2_m, bool lens_moves = false);

// The translation t of image 2 against image 1 (registered2(x) = image2(x + t)) that minimises the
// mean over pixels of min_d W(d, x; t): the pair's own disparity (an off-centre aperture pair shifts
// each point by its blur) is explained by the depth hypotheses, so only a shift common to all depths
// is left for t. A central crop of kShiftSearchSide px, searched coarse to fine: integer shifts
// within ±shift_range_px on a pyramid (half size per level), then ½ and ¼ px steps at full size with
// the hypotheses its pixels chose. Exact sub-pixel shifts (phase ramp on the spectrum). The search
// keeps no shift unless one beats it, and a shift must pass a BIC test against none (the cost
// map's samples counted as area / window_px²).
// Throws PipelineError ("frames", "params.register_range_px") for mismatched images or a range
// outside [0, 64] px.
constexpr int kShiftSearchSide = 256;

struct PairShift {
  cv::Point2d shift;        // px, image 2 read at x + shift
  double cost = 0;          // mean min_d W at the shift (units of σ1)
  double cost_at_zero = 0;  // the same without a shift
  int levels = 0;           // pyramid levels searched
  int evaluations = 0;      // W(d) maps made
  // how the sub-pixel shift was found: "quadratic" (the ¼ px points around the fit through the
  // 3×3 integer costs) or "steps" (½ then ¼ px steps)
  std::string subpixel;
  // The BIC test a non-zero shift must pass (estimate_pair_shift); `rejected` is the shift that
  // failed it (the result is then no shift).
  double samples = 0, log_gain = 0, min_log_gain = 0;
  std::optional<cv::Point2d> rejected;
};

PairShift estimate_pair_shift(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                              const cv::Mat& pattern2, const BlurMap& blur_of,
                              const PairDfdSettings& settings);

// Least-squares cubic through (x_k, w_k), k = 0..n-1, minimised over [lo, hi].
double cubic_minimum(const double* x, const double* w, int n, double lo, double hi);

// cubic_minimum with the sample positions fixed: the least-squares matrix is made once, so each
// new set of values costs a 4×n product (the per-pixel refinement reuses one fit per hypothesis).
// Fewer than 4 samples: the best sample.
class CubicFit {
 public:
  CubicFit(const double* x, int n);
  double minimum(const double* w, double lo, double hi) const;

 private:
  int n_;
  double x0_ = 0.0;
  std::vector<double> x_;
  std::vector<double> m_;  // 4 × n, row-major
};

}  // namespace psfcam::pipeline::coded
