#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <string>
#include <tuple>
#include <utility>

#include "psfcam/pipeline/confidence_calibration.hpp"
#include "psfcam/pipeline/param_table.hpp"
#include "psfcam/pipeline/presets.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"

namespace psfcam::pipeline::sweep {

namespace {

void check_cancel(const std::atomic<bool>* cancel) { throw_if_cancelled(cancel, "the sweep run"); }

// Each frame reduced by `scale` (area average; the last partial block is dropped).
std::vector<cv::Mat> reduce_frames(const std::vector<cv::Mat>& frames, int scale) {
  const cv::Size small(std::max(8, frames.front().cols / scale), std::max(8, frames.front().rows / scale));
  std::vector<cv::Mat> out(frames.size());
  for (std::size_t i = 0; i < frames.size(); ++i) cv::resize(frames[i], out[i], small, 0, 0, cv::INTER_AREA);
  return out;
}

// A map with NaN holes brought to `size` by bilinear interpolation of its known values only (a
// pixel none of whose four neighbours is known stays NaN).
cv::Mat enlarge_with_holes(const cv::Mat& m, cv::Size size) {
  cv::Mat known = (m == m);  // 255 where not NaN
  cv::Mat weight, value, w_big, v_big;
  known.convertTo(weight, CV_32F, 1.0 / 255.0);
  value = m.clone();
  value.setTo(0.0f, ~known);
  cv::resize(weight, w_big, size, 0, 0, cv::INTER_LINEAR);
  cv::resize(value.mul(weight), v_big, size, 0, 0, cv::INTER_LINEAR);
  cv::Mat out(size, CV_32F);
  for (int y = 0; y < size.height; ++y) {
    const float* w = w_big.ptr<float>(y);
    const float* v = v_big.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < size.width; ++x)
      o[x] = w[x] > 1e-6f ? v[x] / w[x] : std::numeric_limits<float>::quiet_NaN();
  }
  return out;
}

// After the stages ran on reduced frames: the index and confidence at full size, and the returned
// image from the full-size registered frames at that index (eq 6.13's reduced image, enlarged,
// where the index is unknown), unless aif_compose=blend keeps that enlarged image.
StageReport restore_full_size(SweepResult& result, const std::vector<cv::Mat>& full,
                              const std::string& compose) {
  StageTimer timer;
  const cv::Size size = full.front().size();
  result.index = enlarge_with_holes(result.index, size);
  cv::Mat confidence;
  cv::resize(result.confidence, confidence, size, 0, 0, cv::INTER_LINEAR);
  result.confidence = confidence;
  cv::Mat blend;
  cv::resize(result.all_in_focus, blend, size, 0, 0, cv::INTER_LINEAR);
  result.all_in_focus = compose == "blend" ? blend : compose_at_index(full, result.index, blend);
  StageReport r;
  r.name = "restore";
  r.model = {{"rule", compose == "blend"
                          ? "index and confidence enlarged bilinearly (known values only); eq 6.13's "
                            "image enlarged"
                          : "index and confidence enlarged bilinearly (known values only); each pixel "
                            "from the full-size registered frame nearest the index"}};
  r.ms = timer.elapsed_ms();
  return r;
}

// clang-format off
#define PSFCAM_SWEEP_FIELD(expr) +[](SweepParams& p) -> auto& { return p.expr; }
// clang-format on

ParamTable<SweepParams> make_sweep_table() {
  using P = Param<SweepParams>;
  const std::vector<std::string> stabilise_modes = {"auto",       "off",    "identity",  "translation",
                                                    "similarity", "affine", "homography"};
  // clang-format off
  std::vector<P> t = {
      {"preset", PSFCAM_SWEEP_FIELD(preset), {}, preset_names(), "", "named parameter set the other keys are laid on: `fast`, `balanced` (the defaults) or `best` (docs/results/frontier/sweep.md)"},
      {"work_scale", PSFCAM_SWEEP_FIELD(work_scale), between(1, 4), {}, "", "run the in-focus, index and fill stages on the registered frames reduced 1, 2 or 4×; the index comes back to full size and the image is composed from the full-size frames"},
      {"d", PSFCAM_SWEEP_FIELD(d), odd_at_least(3), {}, "px", "patch side of eq 6.14's focus weights (thesis value)"},
      {"r", PSFCAM_SWEEP_FIELD(r), at_least(1), {}, "px", "radius of eq 6.16's aggregation window, (2r+1)² box (thesis value)"},
      {"k", PSFCAM_SWEEP_FIELD(k), between(1, 12), {}, "levels", "most pyramid levels for eq 6.17 (thesis value); fewer when the image is small"},
      {"tau", PSFCAM_SWEEP_FIELD(tau), above(0), {}, "frames", "levels agree when their sub-frame indices differ by less than τ (thesis value)"},
      {"m", PSFCAM_SWEEP_FIELD(m), at_least(3), {}, "", "reliable indices a segment needs for a plane fit (thesis value)"},
      {"method", PSFCAM_SWEEP_FIELD(method), {}, {"zhou", "dog"}, "", "`zhou` (thesis ch. 6) or `dog` (difference-of-Gaussians baseline)"},
      {"min_contrast", PSFCAM_SWEEP_FIELD(min_contrast), Range{0, 1, false, true}, {}, "", "level-0 cost contrast (far − best)/far a reliable index needs"},
      {"min_rise", PSFCAM_SWEEP_FIELD(min_rise), at_least(0), {}, "", "a level abstains where its cost rises less than this × the cost within ±τ"},
      {"min_level_agreement", PSFCAM_SWEEP_FIELD(min_level_agreement), between(0, 1), {}, "", "a level votes only while it agrees with level 0 on this share of pixels"},
      {"min_evidence", PSFCAM_SWEEP_FIELD(min_evidence), between(0, 1), {}, "", "share of the largest weight the noise does not explain; below it the index is left to the fill"},
      {"edge_keep", PSFCAM_SWEEP_FIELD(edge_keep), {}, {}, "", "keep a level-0 index within τ of a reliable depth in its window (occlusion edges)"},
      {"cost_guided", PSFCAM_SWEEP_FIELD(cost_guided), at_least(0), {}, "px", "radius of the guided filter of level 0's cost slices, guide = in-focus image (0 = off)"},
      {"cost_guided_eps", PSFCAM_SWEEP_FIELD(cost_guided_eps), above(0), {}, "", "its regularisation (in-focus intensity², full scale 1)"},
      {"similarity", PSFCAM_SWEEP_FIELD(similarity), {}, {"ncc", "absdiff"}, "", "eq 6.16's S: `ncc` (1 − normalised correlation) or `absdiff`"},
      {"stabilise", PSFCAM_SWEEP_FIELD(stabilise.mode), {}, stabilise_modes, "", "`auto` (BIC picks the model), `off`, or a forced model"},
      {"reference_frame", PSFCAM_SWEEP_FIELD(stabilise.reference_frame), at_least(-1), {}, "frame", "frame the others are registered to (−1 = the middle)"},
      {"stabilise_interpolation", PSFCAM_SWEEP_FIELD(stabilise.interpolation), {}, {"lanczos4", "cubic"}, "", "interpolation of the warp onto the reference frame: `lanczos4` (8 taps, passes fine detail at every sub-pixel shift alike) or `cubic` (4 taps, blurs half-pixel shifts more)"},
      {"stabilise_dense", PSFCAM_SWEEP_FIELD(stabilise.dense_fallback), {}, {}, "", "register a neighbour pair the tracks do not explain by dense ECC alignment of the whole pair, a translation (else it is left unregistered)"},
      {"stabilise_dense_response", PSFCAM_SWEEP_FIELD(stabilise.dense_min_response), between(0, 1), {}, "", "least correlation coefficient the dense alignment must reach to be used"},
      {"stabilise_max_step_px", PSFCAM_SWEEP_FIELD(stabilise.max_step_px), above(0), {}, "px", "the largest step a neighbour pair's registration may move a frame corner (a hand moves the camera a few px per frame); a pair beyond it stays unregistered"},
      {"track_features", PSFCAM_SWEEP_FIELD(stabilise.max_features), at_least(8), {}, "", "corners tracked per neighbour pair"},
      {"track_precision_px", PSFCAM_SWEEP_FIELD(stabilise.tracking_precision_px), above(0), {}, "px", "floor of the BIC's residual: a track's precision"},
      {"track_focus_fraction", PSFCAM_SWEEP_FIELD(stabilise.focus_fraction), between(0, 1), {}, "", "track only corners where one frame of the pair has this share of the sharpest energy (0 = every corner)"},
      {"aif_power", PSFCAM_SWEEP_FIELD(aif_power), between(1, 4), {}, "", "eq 6.13 weights W^p (1 = eq 6.14 as written)"},
      {"aif_prefilter", PSFCAM_SWEEP_FIELD(aif_prefilter), {}, {"auto", "on", "off"}, "", "binomial smoothing before the weights' Laplacian: `auto` (when noisy), `on`, `off` (true/false accepted)", {"on", "off"}},
      {"prefilter_noise_ratio", PSFCAM_SWEEP_FIELD(prefilter_noise_ratio), at_least(0), {}, "", "`auto` smooths when 20σ²/max var(∇²F) reaches this"},
      {"hp_prefilter", PSFCAM_SWEEP_FIELD(hp_prefilter), {}, {}, "", "smooth eq 6.16's level-0 high-pass as well"},
      {"coarse_d", PSFCAM_SWEEP_FIELD(coarse_d), or_off(odd_at_least(3)), {}, "px", "patch of the coarse tier (level 1) for pixels the d×d weights cannot resolve"},
      {"scale_snr", PSFCAM_SWEEP_FIELD(scale_snr), above(0), {}, "", "a pixel stays on the fine tier where some weight exceeds this × the noise's variance in the band"},
      {"aif_compose", PSFCAM_SWEEP_FIELD(aif_compose), {}, {"near", "index", "blend"}, "", "returned in-focus image: `near` (frame nearest the final index where the pixel's weights agree with it, eq 6.13 elsewhere), `index` (frame nearest the final index everywhere) or `blend` (eq 6.13)"},
      {"aif_compose_reach", PSFCAM_SWEEP_FIELD(aif_compose_reach), at_least(0), {}, "frames", "`near`: frames within this many of the index count as the index's"},
      {"aif_compose_share", PSFCAM_SWEEP_FIELD(aif_compose_share), between(0, 1), {}, "", "`near`: share of the pixel's Σ W^aif_power those frames must hold"},
      {"fill_refine", PSFCAM_SWEEP_FIELD(fill_refine), at_least(0), {}, "px", "window of the filled-pixel refinement (0 = off)"},
      {"fill_refine_z", PSFCAM_SWEEP_FIELD(fill_refine_z), at_least(0), {}, "σ", "noise deviations a candidate must win by to replace a fill value"},
      {"edge_refine", PSFCAM_SWEEP_FIELD(edge_refine.radius), at_least(0), {}, "px", "radius of the depth-edge refinement (0 = off, and turns the local passes off)"},
      {"edge_refine_sigma", PSFCAM_SWEEP_FIELD(edge_refine.sigma), above(0), {}, "px", "Gaussian window of its focus measure"},
      {"edge_refine_range", PSFCAM_SWEEP_FIELD(edge_refine.min_range), above(0), {}, "frames", "index range in the window that marks a depth edge"},
      {"edge_local", PSFCAM_SWEEP_FIELD(edge_refine.local_passes), at_least(0), {}, "passes", "passes of the local edge refinement (0 = off)"},
      {"edge_local_z", PSFCAM_SWEEP_FIELD(edge_refine.local_z), at_least(0), {}, "σ", "noise deviations a candidate must win by in the local pass"},
      {"edge_local_context", PSFCAM_SWEEP_FIELD(edge_refine.local_context), above(0), {}, "", "ratio above which the window's own structure decides with no margin"},
      {"edge_local_wide", PSFCAM_SWEEP_FIELD(edge_refine.wide_passes), at_least(0), {}, "passes", "passes of the wide local pass after the median (0 = off)"},
      {"edge_local_wide_context", PSFCAM_SWEEP_FIELD(edge_refine.wide_context), above(0), {}, "", "the wide pass's ratio"},
      {"index_median", PSFCAM_SWEEP_FIELD(index_median), odd_at_least(1), {}, "px", "median of the index (1 = off)"},
      {"confidence_spread", PSFCAM_SWEEP_FIELD(confidence_spread), above(0), {}, "frames", "confidence × exp(−(s/spread)²), s the index's spread over the window"},
      {"confidence_window", PSFCAM_SWEEP_FIELD(confidence_window), odd_at_least(1), {}, "px", "side of that window"},
      {"calibrate_confidence", PSFCAM_SWEEP_FIELD(calibrate_confidence), {}, {}, "", "map the confidence score to the probability that the index is within ±1 frame, fitted on simulated sweeps (false: the raw score)"},
      {"seg_sigma", PSFCAM_SWEEP_FIELD(segmentation.sigma), at_least(0), {}, "px", "smoothing before the graph segmentation"},
      {"seg_k", PSFCAM_SWEEP_FIELD(segmentation.k), above(0), {}, "grey levels", "segmentation merge threshold (8-bit grey units; larger = bigger segments)"},
      {"seg_min_size", PSFCAM_SWEEP_FIELD(segmentation.min_size_px), at_least(1), {}, "px", "smallest segment"},
      {"seg_downscale", PSFCAM_SWEEP_FIELD(segmentation.downscale), between(1, 4), {}, "", "segment an image reduced by 1, 2 or 4"},
      {"dog_sigma_fine", PSFCAM_SWEEP_FIELD(dog.sigma_fine_px), above(0), {}, "px", "DoG baseline's inner Gaussian"},
      {"dog_sigma_coarse", PSFCAM_SWEEP_FIELD(dog.sigma_coarse_px), above(0), {}, "px", "its outer Gaussian (> dog_sigma_fine)"},
      {"dog_aggregate_sigma", PSFCAM_SWEEP_FIELD(dog.aggregate_sigma_px), above(0), {}, "px", "Gaussian window over |DoG|"},
      {"dog_median", PSFCAM_SWEEP_FIELD(dog.median_px), odd_at_least(1), {}, "px", "median of the DoG index (1 = off)"},
      {"eps", PSFCAM_SWEEP_FIELD(eps), above(0), {}, "", "ε of eq 6.13"},
  };
  // clang-format on
  std::vector<CrossRule<SweepParams>> rules = {
      {"seg_downscale", [](const SweepParams& p) { return p.segmentation.downscale != 3; },
       "must be 1, 2 or 4"},
      {"work_scale", [](const SweepParams& p) { return p.work_scale != 3; }, "must be 1, 2 or 4"},
      {"dog_sigma_coarse", [](const SweepParams& p) { return p.dog.sigma_coarse_px > p.dog.sigma_fine_px; },
       "must exceed dog_sigma_fine"},
  };
  return ParamTable<SweepParams>("sweep", std::move(t), std::move(rules));
}

#undef PSFCAM_SWEEP_FIELD

}  // namespace

const ParamTable<SweepParams>& sweep_param_table() {
  static const ParamTable<SweepParams> table = make_sweep_table();
  return table;
}

SweepParams parse_sweep_params(const nlohmann::json& params) {
  return sweep_param_table().parse(apply_preset("sweep", params));
}

nlohmann::json to_json(const SweepParams& p) { return sweep_param_table().to_json(p); }

namespace {

// The breakdown maps (docs/results/breakdown/) put the sweep's failure where the focus measure
// finds a consistent index at (nearly) no pixel: with 4.5 % of the pixels consistent a slanted plane
// still came out 0.58 right, with none 0.11–0.28, while the raw score stayed where a fill of a
// textured scene sits. Below this share the run is out of range and its confidence is mapped by the
// table fitted on such runs.
constexpr double kMinReliableFraction = 0.02;
// Between that and this share the index rests mostly on fills: such runs are calibrated by their
// own table ("sparse"), fitted on the simulated runs that fell there.
constexpr double kSparseReliableFraction = 0.5;

// The regime, the calibrated (or raw) confidence and the calibrate_confidence stage (pushed).
Regime calibrate_sweep_confidence(cv::Mat& confidence, double reliable_fraction, bool calibrate,
                                  nlohmann::json& stages) {
  Regime regime;
  regime.measured["reliable_fraction"] = reliable_fraction;
  std::string table_regime = "in_range";
  if (reliable_fraction < kMinReliableFraction) {
    char text[200];
    std::snprintf(
        text, sizeof text,
        "the focus measure found a consistent index at %.1f %% of the pixels (below %.0f %%): too little "
        "texture for the noise, the index is a guess",
        100.0 * reliable_fraction, 100.0 * kMinReliableFraction);
    regime.reasons.emplace_back(text);
    table_regime = "out_of_range";
  } else if (reliable_fraction < kSparseReliableFraction) {
    table_regime = "sparse";
  }
  regime.measured["calibration"] = table_regime;
  StageReport stage;
  stage.name = "calibrate_confidence";
  if (calibrate) {
    const ConfidenceCalibration& table = confidence_calibration("sweep", table_regime);
    const ConfidenceSummary summary = calibrate_confidence(confidence, table);
    stage.model = calibration_report(summary, table);
    add_confidence_rule(regime, summary);
  } else {
    stage.model = {{"calibrated", false}, {"meaning", "the raw score (calibrate_confidence=false)"}};
  }
  stages.push_back(stage.to_json());
  return regime;
}

// What the stages of one run share: its parameters, progress and cancel hooks and the report's
// stage records, in the order they ran.
struct SweepRun {
  const SweepParams& params;
  const ProgressFn& progress;
  const std::atomic<bool>* cancel;
  nlohmann::json stages = nlohmann::json::array();
  // The stabiliser's reductions of the frames it left unmoved, for the index maps' level 1.
  std::vector<cv::Mat> reduced;

  void report_progress(double f, const std::string& stage) const {
    if (progress) progress(f, stage);
  }
  // A stage starts: its progress is reported, then the run stops here if it was cancelled.
  void begin(double f, const std::string& stage) const {
    report_progress(f, stage);
    check_cancel(cancel);
  }
};

void check_sweep_inputs(const std::vector<cv::Mat>& frames, const std::vector<double>& focus_distance_m) {
  const int n = static_cast<int>(frames.size());
  if (n < 2) throw PipelineError("frames", "a sweep needs at least 2 frames, got " + std::to_string(n));
  const cv::Size size = frames.front().size();
  for (int i = 0; i < n; ++i) {
    const auto& f = frames[static_cast<std::size_t>(i)];
    if (f.type() != CV_32FC1 || f.size() != size)
      throw PipelineError("frames",
                          "frame " + std::to_string(i) + " must be CV_32FC1 of the first frame's size");
  }
  if (size.width < 8 || size.height < 8) throw PipelineError("frames", "frames must be at least 8x8 px");
  if (!focus_distance_m.empty() && static_cast<int>(focus_distance_m.size()) != n)
    throw PipelineError("focus_distance_m", "one focus distance per frame expected");
}

// work_scale > 1: the in-focus, index and fill stages run on the registered frames reduced by
// that factor; the index and confidence come back to full size at the end, and the returned
// image is composed from the full-size frames at that index (restore_full_size). Moves the
// full-size frames to `full` and returns their reduction.
std::vector<cv::Mat> reduce_stage(SweepRun& run, std::vector<cv::Mat>& frames, std::vector<cv::Mat>& full) {
  StageTimer reduce_timer;
  full = std::move(frames);
  std::vector<cv::Mat> reduced = reduce_frames(full, run.params.work_scale);
  StageReport reduce;
  reduce.name = "reduce";
  reduce.model = {{"work_scale", run.params.work_scale},
                  {"size", {reduced.front().cols, reduced.front().rows}},
                  {"rule",
                   "area average of each registered frame; d, r, seg_min_size and the other px "
                   "parameters count pixels of the reduced frames"}};
  reduce.ms = reduce_timer.elapsed_ms();
  run.stages.push_back(reduce.to_json());
  return reduced;
}

void dog_stage(SweepRun& run, const std::vector<cv::Mat>& frames, SweepResult& result) {
  run.begin(0.3, "dog_baseline");
  DogResult dog = dog_index_map(frames, run.params.dog);
  run.stages.push_back(dog.report.to_json());
  result.all_in_focus = dog.all_in_focus;
  result.index = dog.index;
  result.confidence = dog.confidence;
}

// Whether eq 6.13's weights are computed on smoothed frames: forced by aif_prefilter, or under
// "auto" by the stack's measured noise-to-texture ratio; `report` records the choice.
struct PrefilterChoice {
  bool on = false;
  double sigma = -1.0;  // estimated by the in-focus stage unless the noise ratio measured it
  nlohmann::json report;
};

PrefilterChoice choose_prefilter(const std::vector<cv::Mat>& frames, const SweepParams& params) {
  PrefilterChoice choice;
  choice.on = params.aif_prefilter == "on";
  choice.report = {{"mode", params.aif_prefilter}};
  if (params.aif_prefilter == "auto") {
    const double ratio = noise_to_texture(frames, &choice.sigma);
    choice.on = ratio >= params.prefilter_noise_ratio;
    choice.report["noise_sigma"] = choice.sigma;
    choice.report["noise_to_texture"] = ratio;
    choice.report["threshold"] = params.prefilter_noise_ratio;
  }
  choice.report["prefilter"] = choice.on;
  return choice;
}

// Why the streamed in-focus image cannot stand for eq 6.13 on `frames` ("" when it can): the
// frames were warped (`warped`) or reduced (`reduced`) after it was made, or it was made with
// other parameters or from other frames. Checks what is known before the image is formed.
std::string streamed_unusable(const StreamedAllInFocus& streamed, const std::vector<cv::Mat>& frames,
                              const SweepParams& params, bool prefilter, bool warped, bool reduced) {
  if (warped) return "stabilisation warped the frames";
  if (reduced) return "the stages run on reduced frames (work_scale)";
  if (streamed.params.d != params.d || streamed.params.eps != params.eps ||
      streamed.params.power != params.aif_power || streamed.params.prefilter != prefilter ||
      streamed.params.coarse_d != params.coarse_d || streamed.params.scale_snr != params.scale_snr)
    return "made with another d, eps, aif_power, prefilter, coarse_d or scale_snr";
  if (streamed.frames != static_cast<int>(frames.size())) return "made from another frame set";
  return "";
}

// The checks of the formed image.
std::string streamed_image_unusable(const StreamedAllInFocus& streamed, const std::vector<cv::Mat>& frames,
                                    const SweepParams& params) {
  if (streamed.image.size() != frames.front().size() || streamed.image.type() != CV_32FC1)
    return "made from another frame set";
  if (params.coarse_d > 0 && !streamed.finished)
    return "its coarse tier was not computed (StreamingAllInFocus::finish)";
  return "";
}

// The streamed image formed (StreamedAllInFocus::form) where it is formed on demand, or its sums
// discarded when `unused` says why it cannot be used. Returns the formed copy and why it is
// unusable ("" when it is usable).
std::pair<StreamedAllInFocus, std::string> formed_streamed(const StreamedAllInFocus& streamed,
                                                           const std::vector<cv::Mat>& frames,
                                                           const SweepParams& params, std::string unused) {
  StreamedAllInFocus formed = streamed;
  if (unused.empty() && streamed.form) {
    try {
      streamed.form(formed, frames);
    } catch (const std::exception& e) {
      unused = std::string("forming it failed: ") + e.what();
    }
  }
  if (!unused.empty() && streamed.discard) streamed.discard();
  if (unused.empty()) unused = streamed_image_unusable(formed, frames, params);
  return {std::move(formed), unused};
}

// The in-focus image (eq 6.13-6.14) and its evidence: the streamed one where it fits these frames,
// computed otherwise.
AllInFocusResult in_focus_stage(const std::vector<cv::Mat>& frames, const SweepParams& params,
                                const PrefilterChoice& prefilter, const StreamedAllInFocus* streamed,
                                bool warped, bool reduced) {
  StageTimer timer;
  std::string streamed_unused;
  StreamedAllInFocus formed;
  if (streamed)
    std::tie(formed, streamed_unused) =
        formed_streamed(*streamed, frames, params,
                        streamed_unusable(*streamed, frames, params, prefilter.on, warped, reduced));
  AllInFocusResult aif;
  if (streamed && streamed_unused.empty()) {
    aif.image = formed.image;
    aif.evidence = formed.evidence;
    aif.report.name = "all_in_focus";
    aif.report.model = {{"source", "accumulated while the frames arrived (eq 6.13-6.14)"},
                        {"d", params.d},
                        {"coarse_d", formed.params.coarse_d},
                        {"scale_snr", formed.params.scale_snr},
                        {"coarse_tier_computed", formed.coarse_fraction > 0.0},
                        {"scale_rule", kCoarseTierRule}};
    aif.report.metrics["coarse_fraction"] = formed.coarse_fraction;
    aif.report.metrics["noise_sigma"] = formed.noise_sigma;
    // The coarse tier and the image, formed here from the sums kept during the capture.
    aif.report.ms = timer.elapsed_ms();
  } else {
    aif = all_in_focus(frames, AllInFocusParams{params.d, params.eps, params.aif_power, prefilter.on,
                                                params.coarse_d, params.scale_snr, prefilter.sigma});
    if (streamed) aif.report.model["streamed_not_used"] = streamed_unused;
  }
  aif.report.model["prefilter_choice"] = prefilter.report;
  return aif;
}

// The multi-scale index maps and their consistent index D0 (eq 6.15-6.17).
MultiScaleIndex index_maps_stage(const std::vector<cv::Mat>& frames, const AllInFocusResult& aif,
                                 const SweepParams& params, std::vector<cv::Mat> reduced) {
  MultiScaleIndex ms =
      multiscale_index_maps(frames, aif.image, index_map_params(params), aif.evidence, std::move(reduced));
  if (cv::countNonZero(ms.reliable == ms.reliable) == 0) {
    // No index agreed across scales (e.g. a textureless stack): keep the single-scale index as a
    // low-confidence guess rather than returning nothing.
    ms.reliable = ms.full_index.clone();
    ms.report.model["fallback"] = "no consistent index at any pixel; level-0 index used";
  }
  return ms;
}

// The refinements of the filled index, in order: filled pixels, depth edges, local edges, median,
// wide local edges. Each one's output replaces `index` (the previous map is freed there).
// No NaN (no consistent index) anywhere: OpenCV's comparisons are false for NaN, so NaN == NaN
// counts the known pixels.
bool has_no_holes(const cv::Mat& index) {
  return cv::countNonZero(index == index) == static_cast<int>(index.total());
}

// A stage that the scene gave nothing to do: its record says so and why, at no cost.
nlohmann::json skipped_stage(const std::string& name, const std::string& why) {
  StageReport skipped;
  skipped.name = name;
  skipped.model = {{"ran", false}, {"why", why}};
  return skipped.to_json();
}

// `aif_noise`: σ as the in-focus stage measured it; a stage without tiers (coarse_d = 0) did not,
// and a streamed image made without them reports −1: then it is measured here, so the fill's noise
// margin never goes silently to 0.
void refine_index(SweepRun& run, const std::vector<cv::Mat>& frames, const cv::Mat& reliable,
                  double aif_noise, cv::Mat& index) {
  const SweepParams& params = run.params;
  double noise = aif_noise;
  if (!(noise > 0.0) && (params.fill_refine > 0.0 || params.edge_refine.local_passes > 0))
    noise = stack_noise_sigma(frames);
  if (has_no_holes(reliable)) {
    run.stages.push_back(skipped_stage("fill_refine", "nothing was filled"));
  } else {
    EdgeRefineResult holes =
        refine_filled(frames, index, reliable, params.fill_refine, noise, params.fill_refine_z);
    run.stages.push_back(holes.report.to_json());
    index = std::move(holes.index);
  }
  EdgeRefineResult edges = refine_depth_edges(frames, index, params.edge_refine);
  run.stages.push_back(edges.report.to_json());
  index = std::move(edges.index);
  EdgeRefineResult local = refine_local_edges(frames, index, params.edge_refine, noise);
  run.stages.push_back(local.report.to_json());
  index = std::move(local.index);
  EdgeRefineResult median = median_index(index, params.index_median);
  run.stages.push_back(median.report.to_json());
  index = std::move(median.index);
  // The wide quadrants after the median: on the simulator's halo 0.945 of the textured pixels
  // before the median, 0.969 after (docs/results/sweep/history-2026-12.md).
  EdgeRefineResult wide = refine_local_edges(frames, index, params.edge_refine, noise, true);
  run.stages.push_back(wide.report.to_json());
  index = std::move(wide.index);
}

// The returned in-focus image from the registered frames at the final index (aif_compose near or
// index); `image` holds eq 6.13's on entry, the fallback where the index does not decide.
StageReport compose_stage(const std::vector<cv::Mat>& frames, const cv::Mat& index, const cv::Mat& evidence,
                          bool prefilter, const SweepParams& params, cv::Mat& image) {
  StageTimer compose_timer;
  StageReport compose;
  compose.name = "compose";
  if (params.aif_compose == "near") {
    const ComposeParams cp{params.aif_compose_reach, params.d,           params.aif_power, prefilter,
                           params.aif_compose_share, params.min_evidence};
    image = compose_near_index(frames, index, image, evidence, cp);
    compose.model["rule"] =
        "the registered frame nearest the final index where the frames within aif_compose_reach of it "
        "hold "
        "aif_compose_share of the eq 6.14 weights W^aif_power and noise does not explain them (evidence "
        ">= "
        "min_evidence); eq 6.13's image elsewhere";
  } else {
    image = compose_at_index(frames, index, image);
    compose.model["rule"] =
        "each pixel from the registered frame nearest its final index (eq 6.13's image where NaN)";
  }
  compose.ms = compose_timer.elapsed_ms();
  return compose;
}

// The confidence from the fill kind and the evidence, lowered where the index spreads.
StageReport confidence_stage(const cv::Mat& fill_kind, const cv::Mat& evidence, const SweepParams& params,
                             SweepResult& result) {
  StageTimer conf_timer;
  result.confidence = fill_confidence(fill_kind, evidence, params.min_evidence);
  scale_confidence_by_index_spread(result.confidence, result.index, params.confidence_window,
                                   params.confidence_spread);
  StageReport conf;
  conf.name = "confidence";
  conf.model["rule"] =
      "{1 consistent, 0.95 plane fill, 0.7 nearest fill} × (the evidence where below "
      "min_evidence) × exp(−(index std over confidence_window² / confidence_spread)²)";
  conf.metrics["mean"] = cv::mean(result.confidence)[0];
  conf.ms = conf_timer.elapsed_ms();
  return conf;
}

// The over-segmentation and the fill of the index's holes, run only where the index has holes:
// without a hole the fill returns the reliable index as it is, so both are skipped (the same
// result; on a plane about a fifth of the sweep's time). `index` receives the filled index; returns
// the fill kind per pixel.
cv::Mat fill_stages(SweepRun& run, OversegmentLater& segmentation, const cv::Mat& reliable, cv::Mat& index) {
  if (has_no_holes(reliable)) {
    const std::string why = "the index has no holes (every pixel is consistent across scales)";
    run.stages.push_back(skipped_stage("oversegment", why));
    run.stages.push_back(skipped_stage("fill", why));
    index = reliable.clone();
    return cv::Mat(reliable.size(), CV_8U, cv::Scalar(kFillReliable));
  }
  run.begin(0.7, "oversegment");
  const Segmentation seg = segmentation.get();
  run.stages.push_back(seg.report.to_json());

  run.begin(0.85, "fill");
  FillResult fill = fill_index_holes(reliable, seg, run.params.m);
  run.stages.push_back(fill.report.to_json());
  index = std::move(fill.index);
  return fill.fill_kind;
}

// The thesis's method (ch. 6) on `frames`, the registered frames or, when `full` holds those, their
// reduction: in-focus image, index maps, over-segmentation and fill, refinements, composed image,
// confidence and, after a reduction, the restore to full size. `warped`: stabilisation moved the
// frames. Returns the share of pixels with an index consistent across scales.
double zhou_stages(SweepRun& run, std::vector<cv::Mat>& frames, std::vector<cv::Mat>& full, bool warped,
                   const StreamedAllInFocus* streamed, SweepResult& result) {
  const SweepParams& params = run.params;
  run.begin(0.25, "all_in_focus");
  const PrefilterChoice prefilter = choose_prefilter(frames, params);
  AllInFocusResult aif = in_focus_stage(frames, params, prefilter, streamed, warped, !full.empty());
  run.stages.push_back(aif.report.to_json());
  result.all_in_focus = aif.image;

  // The over-segmentation needs only the in-focus image: its graph runs on a thread beside the
  // index maps (on a stack without holes, where the fill is skipped, it is work thrown away).
  OversegmentLater segmentation(aif.image, params.segmentation, cv::getNumThreads() > 1);
  run.begin(0.4, "index_maps");
  MultiScaleIndex ms = index_maps_stage(frames, aif, params, std::move(run.reduced));
  run.reduced.clear();
  run.stages.push_back(ms.report.to_json());
  const double reliable_fraction = ms.report.metrics.value("reliable_fraction", 1.0);
  // Only the level-0 costs (confidence) and the reliable index (the fill and its refinement) are
  // needed from here on; the per-level maps go now rather than at the end (peak memory).
  ms.level_maps.clear();
  ms.level_maps.shrink_to_fit();
  ms.full_index.release();

  const cv::Mat fill_kind = fill_stages(run, segmentation, ms.reliable, result.index);

  // The stack is kept until here for the refinements' focus measure, then released (about
  // 20 MB more peak on the bench's 20 × 1280×1024; its peak stays below the 400 MB budget).
  run.begin(0.9, "refine");
  refine_index(run, frames, ms.reliable, aif.report.metrics.value("noise_sigma", -1.0), result.index);
  if (params.aif_compose != "blend" && full.empty())
    run.stages.push_back(
        compose_stage(frames, result.index, aif.evidence, prefilter.on, params, result.all_in_focus)
            .to_json());
  frames.clear();
  frames.shrink_to_fit();

  run.stages.push_back(confidence_stage(fill_kind, aif.evidence, params, result).to_json());
  if (!full.empty()) {
    run.begin(0.93, "restore");
    run.stages.push_back(restore_full_size(result, full, params.aif_compose).to_json());
    full.clear();
    full.shrink_to_fit();
  }
  return reliable_fraction;
}

// The depth map where every frame's focus distance is known; report.json's "depth" entry.
nlohmann::json depth_stage(SweepRun& run, const std::vector<double>& focus_distance_m, SweepResult& result) {
  nlohmann::json depth_info = {{"available", false}};
  const bool distances_known =
      !focus_distance_m.empty() &&
      std::none_of(focus_distance_m.begin(), focus_distance_m.end(), [](double z) { return std::isnan(z); });
  if (distances_known) {
    run.report_progress(0.95, "depth");
    StageTimer depth_timer;
    result.depth = index_to_depth(result.index, focus_distance_m);
    StageReport depth;
    depth.name = "depth";
    depth.model["interpolation"] = "linear in 1/z between the frames around the sub-frame index";
    depth.ms = depth_timer.elapsed_ms();
    run.stages.push_back(depth.to_json());
    depth_info = {{"available", true}};
  } else {
    depth_info["reason"] = "focus distances unknown for some frames";
  }
  return depth_info;
}

const nlohmann::json& stage_named(const nlohmann::json& stages, const std::string& name) {
  static const nlohmann::json none = nlohmann::json::object();
  for (const auto& st : stages)
    if (st.value("name", "") == name) return st;
  return none;
}

bool ran(const nlohmann::json& stage) {
  const nlohmann::json& model = stage.value("model", nlohmann::json::object());
  return !stage.empty() && model.value("ran", true) && !model.value("off", false);
}

// The edge passes act only in the zones where the index spans more than edge_refine_range frames.
void edge_decisions(const nlohmann::json& stages, nlohmann::json& out) {
  for (const char* name : {"edge_refine", "edge_local", "edge_local_wide"}) {
    const nlohmann::json& st = stage_named(stages, name);
    if (st.empty()) continue;
    const nlohmann::json metrics = st.value("metrics", nlohmann::json::object());
    const double zone = metrics.value("edge_fraction", 0.0);
    nlohmann::json measured = {{"edge_fraction", zone}};
    if (metrics.contains("passes_run")) measured["passes_run"] = metrics["passes_run"];
    out.push_back(model_decision(name, ran(st) && zone > 0.0,
                                 "runs in the depth-edge zones (the index spans more than edge_refine_range "
                                 "frames within the window); none: nothing to do",
                                 measured));
  }
}

// report.json's `model_order` for the sweep, from what its stages chose.
nlohmann::json sweep_model_order(const nlohmann::json& stages) {
  nlohmann::json out = nlohmann::json::array();
  const nlohmann::json stab = stage_named(stages, "stabilise").value("model", nlohmann::json::object());
  out.push_back(model_decision("motion_model", stab.value("motion_model", "identity"),
                               stab.value("reason", "stabilise=" + stab.value("mode", std::string("none"))),
                               stab.value("bic", nlohmann::json::object())));
  const nlohmann::json aif = stage_named(stages, "all_in_focus");
  if (!aif.empty()) {
    const nlohmann::json& m = aif["model"];
    out.push_back(model_decision(
        "noise_prefilter", m.value("prefilter_choice", nlohmann::json::object()).value("prefilter", false),
        "aif_prefilter=auto: on when the noise σ over the texture's contrast is at "
        "least prefilter_noise_ratio",
        m.value("prefilter_choice", nlohmann::json::object())));
    out.push_back(model_decision("coarse_tier", m.value("coarse_tier_computed", false),
                                 m.value("scale_rule", ""),
                                 {{"coarse_fraction", aif["metrics"].value("coarse_fraction", 0.0)}}));
  }
  const nlohmann::json levels = stage_named(stages, "index_maps");
  if (!levels.empty()) {
    const nlohmann::json& m = levels["model"];
    out.push_back(
        model_decision("pyramid_levels", m.value("levels_used", 0), m.value("levels_reason", ""),
                       {{"levels_requested", m.value("levels_requested", 0)},
                        {"level_agreement_with_level0",
                         levels["metrics"].value("level_agreement_with_level0", nlohmann::json::array())}}));
    const double holes = 1.0 - levels["metrics"].value("reliable_fraction", 1.0);
    out.push_back(model_decision("fill", ran(stage_named(stages, "fill")),
                                 "over-segment and fill only where the index has holes",
                                 {{"hole_fraction", holes}}));
    out.push_back(model_decision("fill_refine", ran(stage_named(stages, "fill_refine")),
                                 "only where pixels were filled", {{"hole_fraction", holes}}));
  }
  edge_decisions(stages, out);
  return out;
}

}  // namespace

SweepResult run_sweep(std::vector<cv::Mat> frames, const std::vector<double>& focus_distance_m,
                      const SweepParams& params, const ProgressFn& progress, const std::atomic<bool>* cancel,
                      const StreamedAllInFocus* streamed) {
  StageTimer total;
  check_sweep_inputs(frames, focus_distance_m);
  const int n = static_cast<int>(frames.size());
  const cv::Size size = frames.front().size();
  SweepRun run{params, progress, cancel, nlohmann::json::array(), {}};
  SweepResult result;
  double reliable_fraction = 1.0;  // pixels with an index consistent across scales (index_maps)

  run.begin(0.0, "stabilise");
  StabiliseResult stab =
      stabilise_stack(std::move(frames), params.stabilise,
                      streamed && streamed->tracking ? streamed->tracking() : std::vector<TrackingPrep>{});
  run.stages.push_back(stab.report.to_json());
  frames = std::move(stab.frames);
  const bool warped = stab.model != MotionModel::identity;
  // At full size only: a reduced run's frames are others (reduce_stage); the DoG baseline has no levels.
  if (params.work_scale == 1 && params.method != "dog") run.reduced = std::move(stab.reduced);
  stab.reduced.clear();
  // The streamed sums, kept for an image formed on demand, go as soon as no stage can use them.
  if (streamed && streamed->discard && (warped || params.method == "dog" || params.work_scale > 1))
    streamed->discard();

  std::vector<cv::Mat> full;  // the full-size registered frames while the stages run reduced
  if (params.work_scale > 1 && params.method != "dog") frames = reduce_stage(run, frames, full);

  if (params.method == "dog")
    dog_stage(run, frames, result);
  else
    reliable_fraction = zhou_stages(run, frames, full, warped, streamed, result);

  nlohmann::json regime_json;
  if (params.method != "dog") {
    StageTimer calibration_timer;
    const Regime regime = calibrate_sweep_confidence(result.confidence, reliable_fraction,
                                                     params.calibrate_confidence, run.stages);
    run.stages.back()["ms"] = calibration_timer.elapsed_ms();
    regime_json = regime.to_json();
  }
  const nlohmann::json depth_info = depth_stage(run, focus_distance_m, result);

  run.report_progress(1.0, "done");
  result.report = {
      {"method", params.method},
      {"frames", n},
      {"size", {size.width, size.height}},
      {"parameters", to_json(params)},
      {"depth", depth_info},
      {"index_definition", "sharpest frame in a small XYT tube at (x, y) (the thesis's first definition)"}};
  if (!regime_json.is_null()) result.report["regime"] = std::move(regime_json);
  result.report["model_order"] = sweep_model_order(run.stages);
  finish_report(result.report, "sweep", std::move(run.stages), total.elapsed_ms());
  return result;
}

IndexMapParams index_map_params(const SweepParams& params) {
  return IndexMapParams{params.r,
                        params.k,
                        params.tau,
                        params.min_contrast,
                        params.min_rise,
                        params.min_level_agreement,
                        params.hp_prefilter,
                        params.edge_keep,
                        params.similarity == "absdiff" ? Similarity::absdiff : Similarity::ncc,
                        params.min_evidence,
                        params.cost_guided,
                        params.cost_guided_eps};
}

}  // namespace psfcam::pipeline::sweep
