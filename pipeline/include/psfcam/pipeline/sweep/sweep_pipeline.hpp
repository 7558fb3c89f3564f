#pragma once
// The focal-sweep pipeline end to end (docs/methods.md §5, thesis fig. 6.6): stabilise → in-focus image
// → multi-scale index maps → merge → over-segment + fill → sub-frame index, depth, confidence; or
// the difference-of-Gaussians baseline (method=dog).

#include <atomic>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/pipeline/param_table.hpp"
#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/dog_baseline.hpp"
#include "psfcam/pipeline/sweep/edge_refine.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"
#include "psfcam/pipeline/sweep/segment_fill.hpp"
#include "psfcam/pipeline/sweep/stabilise.hpp"

namespace psfcam::pipeline::sweep {

struct SweepParams {
  std::string preset = "balanced";  // the preset the other values were laid on (presets.hpp)
  // The in-focus, index and fill stages on the registered frames reduced by this factor (1, 2 or
  // 4); index and confidence enlarged back, the image composed from the full-size frames.
  int work_scale = 1;
  int d = 7;
  int r = 5;
  int k = 7;
  double tau = 1.0;
  int m = 10;
  double min_contrast = 0.3;         // IndexMapParams::min_contrast
  double min_rise = 0.1;             // IndexMapParams::min_rise
  double min_level_agreement = 0.9;  // IndexMapParams::min_level_agreement
  std::string method = "zhou";       // "zhou" (thesis ch. 6) or "dog" (baseline)
  StabiliseParams stabilise;
  SegmentationParams segmentation;
  DogParams dog;
  double eps = 1e-10;
  int aif_power = 2;  // all-in-focus weights W^aif_power (AllInFocusParams::power)
  // Binomial smoothing before the Laplacian (high_pass): of eq 6.14's weights (AllInFocusParams::
  // prefilter) and of eq 6.16's level-0 cost (IndexMapParams::prefilter). Measured on the
  // simulator (docs/results/sweep/history-2026-12.md): the weights gain from it, the cost loses at
  // occlusion edges.
  // "auto" smooths the weights' input when noise_to_texture(frames) ≥ prefilter_noise_ratio;
  // "on" / "off" force it.
  std::string aif_prefilter = "auto";
  double prefilter_noise_ratio = 0.03;
  bool hp_prefilter = false;
  bool edge_keep = true;           // IndexMapParams::keep_level0_at_edges
  int coarse_d = 15;               // AllInFocusParams::coarse_d (0 = no coarse tier)
  double scale_snr = 8.0;          // AllInFocusParams::scale_snr
  double min_evidence = 0.5;       // IndexMapParams::min_evidence
  int cost_guided = 8;             // IndexMapParams::guided_radius (px, 0 = off)
  double cost_guided_eps = 1e-3;   // IndexMapParams::guided_eps
  std::string similarity = "ncc";  // eq 6.16's S: ncc | absdiff (IndexMapParams::similarity)
  // The returned in-focus image: "near" (compose_near_index) takes each pixel from the frame
  // nearest its final index where the frames within aif_compose_reach of the index hold at least
  // aif_compose_share of the pixel's eq 6.14 weights W^aif_power, eq 6.13's image elsewhere;
  // "index" takes the nearest frame everywhere (compose_at_index); "blend" keeps eq 6.13's
  // weighted mean, which the index stages use as their reference either way.
  std::string aif_compose = "near";
  double aif_compose_reach = 1.0;
  double aif_compose_share = 0.5;
  double fill_refine = 6.0;    // refine_filled's Gaussian window (px, 0 = off)
  double fill_refine_z = 2.0;  // refine_filled's margin over noise (standard deviations)
  EdgeRefineParams
      edge_refine;        // keys edge_refine (radius px, 0 = off), edge_refine_sigma, edge_refine_range
  int index_median = 11;  // median_index's window (odd px, 1 = off): 2r+1, eq 6.16's window
  double confidence_spread = 1.5;    // frames: scale_confidence_by_index_spread
  int confidence_window = 5;         // odd px: the window of that spread
  bool calibrate_confidence = true;  // map the score to P(index within ±1 frame) (confidence_calibration.hpp)
};

// The sweep's parameters, declared once (sweep_pipeline.cpp): their keys, members, ranges, units
// and docs. parse_sweep_params and to_json use it; `psfcam params sweep` prints it.
const ParamTable<SweepParams>& sweep_param_table();

// From `--set` style parameters (an object, or null for the defaults), laid on the preset their
// "preset" key names (presets.hpp; balanced when absent). Values may be numbers or
// numeric strings, booleans true/false or "true"/"false". Throws PipelineError("params.<key>") for
// an unknown key, a wrong type or a value out of range.
SweepParams parse_sweep_params(const nlohmann::json& params);
nlohmann::json to_json(const SweepParams& params);

// The index-map stage's parameters as the sweep passes them (its r, k, τ, thresholds, high-pass,
// similarity and the guided filter of the cost slices).
IndexMapParams index_map_params(const SweepParams& params);

struct SweepResult {
  cv::Mat all_in_focus;   // CV_32F 0..1 grey
  cv::Mat index;          // CV_32F 0-based sub-frame index, NaN unknown
  cv::Mat depth;          // CV_32F metres (empty when focus distances are unknown)
  cv::Mat confidence;     // CV_32F 0..1
  nlohmann::json report;  // stages, model choices, parameters
};

using ProgressFn = std::function<void(double, const std::string&)>;

// An in-focus image accumulated while the frames arrived (StreamingAllInFocus). run_sweep uses it
// instead of recomputing eq 6.13 when stabilisation left the frames unwarped (identity model) and
// it was made with the run's d and ε; otherwise it recomputes and says why in the report.
struct StreamedAllInFocus {
  cv::Mat image;
  AllInFocusParams params;
  int frames = 0;
  cv::Mat evidence;              // AllInFocusResult::evidence
  bool finished = true;          // StreamingAllInFocus::finish() has run (the coarse tier is in the image)
  double coarse_fraction = 0.0;  // share of pixels on the coarse tier
  double noise_sigma = -1.0;     // σ the tiers used
  // Set when the image is formed only if the run uses it (the daemon's live path: the coarse tier
  // and the image would be wasted on frames that stabilisation warps). Called with the run's
  // frames, unwarped, it fills image, evidence, finished, coarse_fraction and noise_sigma of the
  // copy it is given. `discard` frees what `form` would have used, when the run does not use it.
  // Unset, the fields above hold the image already.
  std::function<void(StreamedAllInFocus&, const std::vector<cv::Mat>&)> form;
  std::function<void()> discard;
  // The stabiliser's per-frame half made as the frames arrived (StreamingAllInFocus::take_tracking),
  // taken once, before stabilisation. Unset: the stabiliser prepares every frame.
  std::function<std::vector<TrackingPrep>()> tracking;
};

// `frames`: CV_32F 0..1 grey, same size, ≥ 2. `focus_distance_m`: per frame (NaN unknown), or
// empty. Throws PipelineError("cancel", …) when `cancel` becomes true between stages.
SweepResult run_sweep(std::vector<cv::Mat> frames, const std::vector<double>& focus_distance_m,
                      const SweepParams& params, const ProgressFn& progress = {},
                      const std::atomic<bool>* cancel = nullptr,
                      const StreamedAllInFocus* streamed = nullptr);

}  // namespace psfcam::pipeline::sweep
