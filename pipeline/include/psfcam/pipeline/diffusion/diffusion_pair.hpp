#pragma once
// Depth from diffusion (thesis ch. 5, docs/methods.md §4): from a clear image F1 (no diffuser) and a
// diffused image F2 of the same scene, estimate per pixel the diffusion size S (px) and from it the
// depth behind the diffuser (eq 5.4 with each pixel's field angle).
//
// Stages, each a free function over cv::Mat:
//   1. estimate_reflection / remove_reflection — F2' = a·F2 + b from the diffuser's surface reflection
//      (§5.3.1), a and b shared by colour channels, removed before estimation;
//   2. estimate_diffusion_sizes — R_s = H[F1 ⊗ D_s − F2] (eq 5.9) for every sampled size s, H a
//      difference-of-Gaussians band-pass, aggregated locally; S = argmin_s (eq 5.8) refined to a
//      fraction of a sample; confidence from the energy curve;
//   3. optics::depth_map_from_diffusion_sizes — Z from S (eq 5.4).
// run_diffusion_pair chains them for one pair and reports what it chose.

#include <atomic>
#include <filesystem>
#include <functional>
#include <limits>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/optics/diffuser.hpp"

namespace psfcam::pipeline::diffusion {

// ---- reflections off the diffuser (§5.3.1) ----

struct ReflectionModel {
  double a = 1.0;  // F2' = a·F2 + b
  double b = 0.0;
  // "channel_means" (colour: three channel means, least squares for a and b, the thesis's way),
  // "mean_ratio" (one equation: b = 0, a = ratio of the means), "mean_ratio_given_b" (b known),
  // or "none".
  std::string method = "none";
  int samples = 0;  // equations used
};

// clear, diffused: CV_32F with 1 or 3 channels, same size, linear (0..1). Diffusion keeps means
// (kernel energy 1), so mean(F2'_c) = a·mean(F1_c) + b for every channel c. known_b: a veil
// measured elsewhere (NaN = unknown). A grey pair gives one equation, so b is taken as 0 unless
// known. (Fitting local block means instead was tried and rejected: diffusion moves light between
// blocks and biased a by 5–10 % on the simulator's cards.)
ReflectionModel estimate_reflection(const cv::Mat& clear, const cv::Mat& diffused,
                                    double known_b = std::numeric_limits<double>::quiet_NaN());
// (F2' − b) / a
cv::Mat remove_reflection(const cv::Mat& diffused, const ReflectionModel& model);

// ---- diffusion-size search (eq 5.7–5.9) ----

struct DiffusionSearchParams {
  optics::DiffuserProfile profile = optics::DiffuserProfile::kGaussian;
  std::vector<double> sizes_px;    // sampled sizes s (increasing), r of eq 5.3 (Gaussian: std)
  double highpass_inner_px = 0.7;  // DoG inner σ: suppresses pixel noise
  double highpass_outer_px = 0.0;  // DoG outer σ: removes illumination change; 0 = 8 px
  int window_radius_px = 12;       // local aggregation box radius
  double noise_sigma = -1.0;       // clear-image noise σ (0..1 units); < 0 = estimate it
  int fft_threads = 2;             // sizes searched in parallel, each on a single-threaded transform
  // A narrowed search (size_range=auto): sizes of the full range left out of sizes_px, a few of
  // which are still costed. mean_weights (one per sizes_px, then one per outside_sizes_px; empty =
  // 1 each) are the costed energies' weights in the mean energy over the full range the
  // confidence is measured against (each left-out size interpolated between its costed
  // neighbours), so that the score keeps the full search's meaning. A pixel an outside size
  // explains better than every size in sizes_px lies outside the searched range: confidence 0,
  // at_range_end. open_below / open_above: the full range goes on below the first / above the
  // last of sizes_px, so a pixel whose best is that end is outside too (confidence 0).
  std::vector<double> outside_sizes_px;
  std::vector<double> mean_weights;
  bool open_below = false;
  bool open_above = false;
  // The images are padded for this size at least (a narrowed search gives the full range's
  // largest, so that its transform, and with it every energy, is the full search's); 0 = none.
  double pad_for_size_px = 0.0;
};

struct DiffusionSearchResult {
  cv::Mat size_px;                 // CV_32FC1 sub-sample diffusion size
  cv::Mat confidence;              // CV_32FC1 0..1
  cv::Mat at_range_end;            // CV_8UC1 255 where the arg-min is the first / last sampled size
  double noise_sigma = 0.0;        // used for the noise bias correction
  double highpass_outer_px = 0.0;  // the DoG outer σ used
  cv::Size fft_size;               // padded transform size
  int fft_threads = 1;             // workers used (fft_threads, at most one per size)
  double mean_min_energy = 0.0;    // mean over the pixels of the least energy over the sizes
  double outside_fraction = 0.0;   // share of the pixels whose best lies outside sizes_px (narrowed)
};

using ProgressFn = std::function<void(double fraction, const std::string& stage)>;

// clear, diffused: CV_32FC1, same size, reflection already removed. The residual's noise term
// σ²·Σ|H·D_s|² (noise of F1 passed through H and D_s) shrinks as s grows and would bias S upward;
// it is known in closed form per s and subtracted. Throws PipelineError for bad input.
DiffusionSearchResult estimate_diffusion_sizes(const cv::Mat& clear, const cv::Mat& diffused,
                                               const DiffusionSearchParams& params,
                                               const ProgressFn& progress = {},
                                               const std::atomic<bool>* cancel = nullptr);

// Robust noise σ of an image (CV_32FC1): median absolute response of the 3×3 Laplacian-difference
// mask [1 −2 1; −2 4 −2; 1 −2 1] over its L2 norm (6), scaled by 1/0.6745. Texture inflates it a
// little; the median keeps edges from dominating.
double estimate_noise_sigma(const cv::Mat& image);

// ---- the sizes a scene shows (size_range=auto) ----

struct SizeRange {
  std::vector<double> sizes_px;          // the sizes to search: full's, or a run of them
  std::vector<double> outside_sizes_px;  // left-out sizes still costed (DiffusionSearchParams)
  std::vector<double> mean_weights;
  bool open_below = false;
  bool open_above = false;
  bool narrowed = false;
  std::string criterion;    // what decided it (a fallback says why)
  nlohmann::json measured;  // the coarse pass's figures
};

// From the full range's sizes `full` (evenly spaced, increasing) and the search parameters for the
// full-resolution pair (noise_sigma resolved, ≥ 0): the coarse pass on the pair reduced 2x (every
// second size halved, window, band-pass and noise σ halved) and, from its confident pixels' 2nd and
// 98th percentile sizes widened by kSizeRangeMarginSteps steps, the run of `full` to search; the
// full range when mode is "full", when there are fewer than kMinSizesToNarrow sizes, when too few
// pixels are confident, when too many choices sit at an end of the range, or when the narrowed
// search would cost nearly as much as the full one. Throws PipelineError("size_range") for a mode
// other than "auto" or "full".
// The pair reduced 2× (2×2 means; an odd last row or column is dropped), and the search's
// parameters for it: every size, the window, both band-pass σs, the noise σ and the padding
// halved (a 2×2 mean halves white noise's σ). The coarse pass of size_range=auto and work_scale=2.
cv::Mat half_size(const cv::Mat& image);
DiffusionSearchParams halved_params(const DiffusionSearchParams& params);

constexpr int kMinSizesToNarrow = 16;
constexpr int kSizeRangeMarginSteps = 3;
SizeRange choose_size_range(const cv::Mat& clear, const cv::Mat& diffused, const std::vector<double>& full,
                            const DiffusionSearchParams& params, const std::string& mode,
                            const std::atomic<bool>* cancel = nullptr);

// ---- one pair end to end ----

struct DiffusionPairConfig {
  std::string preset = "balanced";  // the preset config_from_rig laid the parameters on (presets.hpp)
  optics::Diffuser diffuser;
  std::string profile_from = "rig.diffuser.profile";  // where the diffuser's profile came from
  // The rig does not say (no profile, no FWHM) and no params.diffuser: run_diffusion_pair searches
  // with each profile and keeps the one whose best sizes leave the lower mean residual.
  bool choose_profile = false;
  optics::DiffuserCamera camera;
  // Depth range to search (mm behind the diffuser). The sampled sizes span the sizes this range
  // produces anywhere in the frame (eq 5.3 at the centre and at the corners).
  double depth_min_mm = 0.0;
  double depth_max_mm = 0.0;  // 0 = from max_size_px
  double max_size_px = 16.0;  // used when depth_max_mm is 0
  int hypotheses = 30;
  // "auto": a coarse pass on the pair reduced 2x narrows the sizes to those the scene shows, at
  // the same step (falls back to the full range when unsure); "full": the whole range.
  std::string size_range = "auto";
  int window_radius_px = 12;
  // 2: the search runs on the pair reduced 2× (half_size, halved_params) and its sizes and
  // confidence come back to full size by linear interpolation: a quarter of the pixels.
  int work_scale = 1;
  double highpass_inner_px = 0.7;
  double highpass_outer_px = 0.0;
  double noise_sigma = -1.0;
  bool correct_reflection = true;
  double reflection_b = std::numeric_limits<double>::quiet_NaN();  // known veil, NaN = estimate
  double min_confidence = 0.05;  // depth is NaN below this (on the raw score)
  bool calibrate_confidence =
      true;  // the returned confidence is P(depth within ±0.05 mm) (confidence_calibration.hpp)
  int fft_threads = 2;
};

struct DiffusionPairResult {
  cv::Mat size_px;     // CV_32FC1 diffusion size (px), NaN where unknown
  cv::Mat depth_mm;    // CV_32FC1 depth behind the diffuser (mm), NaN where unknown
  cv::Mat confidence;  // CV_32FC1 0..1
  ReflectionModel reflection;
  nlohmann::json report;  // parameters chosen, per-stage time, quality figures
};

// clear, diffused: CV_32F 0..1, 1 or 3 channels (colour is used for the reflection fit and then
// converted to grey). With config.choose_profile, the pair is run with the Gaussian and the
// pillbox profile and the run whose sizes leave the lower mean residual energy is returned
// (report.diffuser.profile_choice has both figures; twice the time).
DiffusionPairResult run_diffusion_pair(const cv::Mat& clear, const cv::Mat& diffused,
                                       const DiffusionPairConfig& config, const ProgressFn& progress = {},
                                       const std::atomic<bool>* cancel = nullptr);

// Reads the rig profile's "diffuser" {profile, angle_deg | fwhm_deg, distance_mm} and "optics"
// {focal_length_mm, pixel_pitch_um} and the mode parameters (`params`, `--set k=v`) into a config
// for images of `image_size`. V: params.lens_sensor_mm, else the thin lens focused at
// focus_distance_mm (params, or the frame's focus distance), else focused on the diffuser plane.
// Throws PipelineError naming the field.
DiffusionPairConfig config_from_rig(const nlohmann::json& rig, const nlohmann::json& params,
                                    cv::Size image_size, double focus_distance_mm = 0.0);

// diffusion.tif (px), depth.tif (mm behind the diffuser), confidence.tif (float32, NaN = unknown),
// diffusion.png / depth.png / confidence.png previews and report.json, each written atomically into
// `dir` (created if missing).
void write_diffusion_outputs(const std::filesystem::path& dir, const DiffusionPairResult& result);

// A captured frame (8/16-bit integer or float, 1 or 3 channels) as CV_32F in 0..1, channels kept:
// integers are divided by 2^bit_depth − 1.
cv::Mat to_unit_float(const cv::Mat& frame, int bit_depth);

}  // namespace psfcam::pipeline::diffusion
