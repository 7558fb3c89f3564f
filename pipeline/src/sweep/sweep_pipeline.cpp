#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"

#include <cmath>
#include <limits>
#include <string>

namespace psfcam::pipeline::sweep {

namespace {

double number_param(const std::string& key, const nlohmann::json& v) {
  if (v.is_number()) return v.get<double>();
  if (v.is_string()) {
    const std::string s = v.get<std::string>();
    try {
      std::size_t used = 0;
      const double x = std::stod(s, &used);
      if (used == s.size()) return x;
    } catch (const std::exception&) {
    }
  }
  throw PipelineError("params." + key, "params." + key + " must be a number, got " + v.dump());
}

int int_param(const std::string& key, const nlohmann::json& v) {
  const double x = number_param(key, v);
  if (x != std::floor(x) || std::abs(x) > 1e9)
    throw PipelineError("params." + key, "params." + key + " must be an integer, got " + v.dump());
  return static_cast<int>(x);
}

// Like the numbers, a boolean may come as text ("--set edge_keep=false" from a shell).
bool bool_param(const std::string& key, const nlohmann::json& v) {
  if (v.is_boolean()) return v.get<bool>();
  if (v == "true" || v == "false") return v == "true";
  throw PipelineError("params." + key, "params." + key + " must be true or false, got " + v.dump());
}

std::string string_param(const std::string& key, const nlohmann::json& v) {
  if (v.is_string()) return v.get<std::string>();
  throw PipelineError("params." + key, "params." + key + " must be a string, got " + v.dump());
}

void require(bool ok, const std::string& key, const std::string& what) {
  if (!ok) throw PipelineError("params." + key, "params." + key + " " + what);
}

void check_cancel(const std::atomic<bool>* cancel) {
  throw_if_cancelled(cancel, "the sweep run");
}

}  // namespace

SweepParams parse_sweep_params(const nlohmann::json& params) {
  SweepParams p;
  if (params.is_null()) return p;
  if (!params.is_object()) throw PipelineError("params", "sweep parameters must be a JSON object");
  for (const auto& [key, v] : params.items()) {
    if (key == "d") p.d = int_param(key, v);
    else if (key == "r") p.r = int_param(key, v);
    else if (key == "k") p.k = int_param(key, v);
    else if (key == "tau") p.tau = number_param(key, v);
    else if (key == "m") p.m = int_param(key, v);
    else if (key == "min_contrast") p.min_contrast = number_param(key, v);
    else if (key == "min_rise") p.min_rise = number_param(key, v);
    else if (key == "min_level_agreement") p.min_level_agreement = number_param(key, v);
    else if (key == "method") p.method = string_param(key, v);
    else if (key == "stabilise") p.stabilise.mode = string_param(key, v);
    else if (key == "reference_frame") p.stabilise.reference_frame = int_param(key, v);
    else if (key == "track_features") p.stabilise.max_features = int_param(key, v);
    else if (key == "track_precision_px") p.stabilise.tracking_precision_px = number_param(key, v);
    else if (key == "track_focus_fraction") p.stabilise.focus_fraction = number_param(key, v);
    else if (key == "min_motion_px") p.stabilise.min_motion_px = number_param(key, v);
    else if (key == "seg_sigma") p.segmentation.sigma = number_param(key, v);
    else if (key == "seg_k") p.segmentation.k = number_param(key, v);
    else if (key == "seg_min_size") p.segmentation.min_size_px = int_param(key, v);
    else if (key == "seg_downscale") p.segmentation.downscale = int_param(key, v);
    else if (key == "dog_sigma_fine") p.dog.sigma_fine_px = number_param(key, v);
    else if (key == "dog_sigma_coarse") p.dog.sigma_coarse_px = number_param(key, v);
    else if (key == "dog_aggregate_sigma") p.dog.aggregate_sigma_px = number_param(key, v);
    else if (key == "dog_median") p.dog.median_px = int_param(key, v);
    else if (key == "eps") p.eps = number_param(key, v);
    else if (key == "aif_power") p.aif_power = int_param(key, v);
    else if (key == "aif_prefilter") p.aif_prefilter = v.is_boolean() ? (v.get<bool>() ? "on" : "off") : string_param(key, v);
    else if (key == "prefilter_noise_ratio") p.prefilter_noise_ratio = number_param(key, v);
    else if (key == "hp_prefilter") p.hp_prefilter = bool_param(key, v);
    else if (key == "edge_keep") p.edge_keep = bool_param(key, v);
    else if (key == "similarity") p.similarity = string_param(key, v);
    else if (key == "aif_compose") p.aif_compose = string_param(key, v);
    else if (key == "coarse_d") p.coarse_d = int_param(key, v);
    else if (key == "min_evidence") p.min_evidence = number_param(key, v);
    else if (key == "scale_snr") p.scale_snr = number_param(key, v);
    else if (key == "fill_refine") p.fill_refine = number_param(key, v);
    else if (key == "fill_refine_z") p.fill_refine_z = number_param(key, v);
    else if (key == "edge_refine") p.edge_refine.radius = int_param(key, v);
    else if (key == "edge_refine_sigma") p.edge_refine.sigma = number_param(key, v);
    else if (key == "edge_refine_range") p.edge_refine.min_range = number_param(key, v);
    else if (key == "edge_local") p.edge_refine.local_passes = int_param(key, v);
    else if (key == "edge_local_wide") p.edge_refine.wide_passes = int_param(key, v);
    else if (key == "edge_local_z") p.edge_refine.local_z = number_param(key, v);
    else if (key == "edge_local_context") p.edge_refine.local_context = number_param(key, v);
    else if (key == "edge_local_wide_context") p.edge_refine.wide_context = number_param(key, v);
    else if (key == "index_median") p.index_median = int_param(key, v);
    else if (key == "confidence_spread") p.confidence_spread = number_param(key, v);
    else
      throw PipelineError("params." + key,
                          "unknown sweep parameter '" + key +
                              "' (known: d, r, k, tau, m, min_contrast, min_rise, min_level_agreement, method, stabilise, reference_frame, "
                              "track_features, track_precision_px, track_focus_fraction, min_motion_px, seg_sigma, seg_k, seg_min_size, seg_downscale, "
                              "dog_sigma_fine, dog_sigma_coarse, dog_aggregate_sigma, dog_median, eps, aif_power, aif_prefilter, aif_compose, prefilter_noise_ratio, hp_prefilter, edge_keep, similarity, coarse_d, scale_snr, min_evidence, fill_refine, fill_refine_z, edge_refine, edge_refine_sigma, edge_refine_range, edge_local, edge_local_wide, edge_local_z, edge_local_context, edge_local_wide_context, index_median, confidence_spread)");
  }
  require(p.d >= 3 && p.d % 2 == 1, "d", "must be an odd patch size ≥ 3");
  require(p.r >= 1, "r", "must be ≥ 1");
  require(p.k >= 1 && p.k <= 12, "k", "must be 1..12 pyramid levels");
  require(p.tau > 0.0, "tau", "must be > 0 frames");
  require(p.m >= 3, "m", "must be ≥ 3 (a plane needs three points)");
  require(p.min_contrast >= 0.0 && p.min_contrast < 1.0, "min_contrast", "must be in [0, 1)");
  require(p.min_rise >= 0.0, "min_rise", "must be ≥ 0");
  require(p.min_level_agreement >= 0.0 && p.min_level_agreement <= 1.0, "min_level_agreement", "must be in [0, 1]");
  require(p.method == "zhou" || p.method == "dog", "method", "must be zhou or dog");
  require(p.stabilise.mode == "auto" || p.stabilise.mode == "off" ||
              motion_model_from_string(p.stabilise.mode).has_value(),
          "stabilise", "must be auto, off, identity, translation, similarity, affine or homography");
  require(p.stabilise.reference_frame >= -1, "reference_frame", "must be ≥ 0 (or -1 = middle)");
  require(p.stabilise.max_features >= 8, "track_features", "must be ≥ 8");
  require(p.stabilise.tracking_precision_px > 0.0, "track_precision_px", "must be > 0");
  require(p.stabilise.min_motion_px >= 0.0, "min_motion_px", "must be ≥ 0 px (0 applies any chosen model)");
  require(p.stabilise.focus_fraction >= 0.0 && p.stabilise.focus_fraction <= 1.0, "track_focus_fraction",
          "must be in [0, 1] (0 tracks every corner)");
  require(p.segmentation.sigma >= 0.0, "seg_sigma", "must be ≥ 0");
  require(p.segmentation.k > 0.0, "seg_k", "must be > 0");
  require(p.segmentation.min_size_px >= 1, "seg_min_size", "must be ≥ 1 px");
  require(p.segmentation.downscale == 1 || p.segmentation.downscale == 2 || p.segmentation.downscale == 4,
          "seg_downscale", "must be 1, 2 or 4");
  require(p.dog.sigma_fine_px > 0.0, "dog_sigma_fine", "must be > 0");
  require(p.dog.sigma_coarse_px > p.dog.sigma_fine_px, "dog_sigma_coarse", "must exceed dog_sigma_fine");
  require(p.dog.aggregate_sigma_px > 0.0, "dog_aggregate_sigma", "must be > 0");
  require(p.dog.median_px >= 1 && p.dog.median_px % 2 == 1, "dog_median", "must be odd and ≥ 1");
  require(p.eps > 0.0, "eps", "must be > 0");
  require(p.aif_power >= 1 && p.aif_power <= 4, "aif_power", "must be 1..4");
  require(p.aif_prefilter == "auto" || p.aif_prefilter == "on" || p.aif_prefilter == "off", "aif_prefilter",
          "must be auto, on, off, true or false");
  require(p.prefilter_noise_ratio >= 0.0, "prefilter_noise_ratio", "must be ≥ 0");
  require(p.similarity == "ncc" || p.similarity == "absdiff", "similarity", "must be ncc or absdiff");
  require(p.aif_compose == "index" || p.aif_compose == "blend", "aif_compose", "must be index or blend");
  require(p.coarse_d == 0 || (p.coarse_d >= 3 && p.coarse_d % 2 == 1), "coarse_d",
          "must be 0 (off) or an odd patch size ≥ 3");
  require(p.scale_snr > 0.0, "scale_snr", "must be > 0");
  require(p.min_evidence >= 0.0 && p.min_evidence <= 1.0, "min_evidence", "must be in [0, 1]");
  require(p.fill_refine >= 0.0, "fill_refine", "must be ≥ 0 px (0 = off)");
  require(p.fill_refine_z >= 0.0, "fill_refine_z", "must be ≥ 0 standard deviations");
  require(p.edge_refine.radius >= 0, "edge_refine", "must be ≥ 0 px (0 = off)");
  require(p.edge_refine.sigma > 0.0, "edge_refine_sigma", "must be > 0 px");
  require(p.edge_refine.min_range > 0.0, "edge_refine_range", "must be > 0 frames");
  require(p.edge_refine.local_passes >= 0, "edge_local", "must be ≥ 0 passes (0 = off)");
  require(p.edge_refine.wide_passes >= 0, "edge_local_wide", "must be ≥ 0 passes (0 = off)");
  require(p.edge_refine.local_z >= 0.0, "edge_local_z", "must be ≥ 0 standard deviations");
  require(p.edge_refine.local_context > 0.0, "edge_local_context", "must be > 0");
  require(p.edge_refine.wide_context > 0.0, "edge_local_wide_context", "must be > 0");
  require(p.index_median >= 1 && p.index_median % 2 == 1, "index_median", "must be odd and ≥ 1 (1 = off)");
  require(p.confidence_spread > 0.0, "confidence_spread", "must be > 0 frames");
  return p;
}

nlohmann::json to_json(const SweepParams& p) {
  return {{"d", p.d},
          {"r", p.r},
          {"k", p.k},
          {"tau", p.tau},
          {"m", p.m},
          {"min_contrast", p.min_contrast},
          {"min_rise", p.min_rise},
          {"min_level_agreement", p.min_level_agreement},
          {"method", p.method},
          {"stabilise", p.stabilise.mode},
          {"reference_frame", p.stabilise.reference_frame},
          {"track_features", p.stabilise.max_features},
          {"track_precision_px", p.stabilise.tracking_precision_px},
          {"track_focus_fraction", p.stabilise.focus_fraction},
          {"min_motion_px", p.stabilise.min_motion_px},
          {"seg_sigma", p.segmentation.sigma},
          {"seg_k", p.segmentation.k},
          {"seg_min_size", p.segmentation.min_size_px},
          {"seg_downscale", p.segmentation.downscale},
          {"dog_sigma_fine", p.dog.sigma_fine_px},
          {"dog_sigma_coarse", p.dog.sigma_coarse_px},
          {"dog_aggregate_sigma", p.dog.aggregate_sigma_px},
          {"dog_median", p.dog.median_px},
          {"eps", p.eps},
          {"aif_power", p.aif_power},
          {"aif_prefilter", p.aif_prefilter},
          {"prefilter_noise_ratio", p.prefilter_noise_ratio},
          {"hp_prefilter", p.hp_prefilter},
          {"edge_keep", p.edge_keep},
          {"similarity", p.similarity},
          {"aif_compose", p.aif_compose},
          {"coarse_d", p.coarse_d},
          {"scale_snr", p.scale_snr},
          {"min_evidence", p.min_evidence},
          {"fill_refine", p.fill_refine},
          {"fill_refine_z", p.fill_refine_z},
          {"edge_refine", p.edge_refine.radius},
          {"edge_refine_sigma", p.edge_refine.sigma},
          {"edge_refine_range", p.edge_refine.min_range},
          {"edge_local", p.edge_refine.local_passes},
          {"edge_local_wide", p.edge_refine.wide_passes},
          {"edge_local_z", p.edge_refine.local_z},
          {"edge_local_context", p.edge_refine.local_context},
          {"edge_local_wide_context", p.edge_refine.wide_context},
          {"index_median", p.index_median},
          {"confidence_spread", p.confidence_spread}};
}

SweepResult run_sweep(std::vector<cv::Mat> frames, const std::vector<double>& focus_distance_m,
                      const SweepParams& params, const ProgressFn& progress, const std::atomic<bool>* cancel,
                      const StreamedAllInFocus* streamed) {
  StageTimer total;
  auto report_progress = [&](double f, const std::string& stage) {
    if (progress) progress(f, stage);
  };
  const int n = static_cast<int>(frames.size());
  if (n < 2) throw PipelineError("frames", "a sweep needs at least 2 frames, got " + std::to_string(n));
  const cv::Size size = frames.front().size();
  for (int i = 0; i < n; ++i) {
    const auto& f = frames[static_cast<std::size_t>(i)];
    if (f.type() != CV_32FC1 || f.size() != size)
      throw PipelineError("frames", "frame " + std::to_string(i) + " must be CV_32FC1 of the first frame's size");
  }
  if (size.width < 8 || size.height < 8)
    throw PipelineError("frames", "frames must be at least 8x8 px");
  if (!focus_distance_m.empty() && static_cast<int>(focus_distance_m.size()) != n)
    throw PipelineError("focus_distance_m", "one focus distance per frame expected");

  SweepResult result;
  nlohmann::json stages = nlohmann::json::array();

  report_progress(0.0, "stabilise");
  check_cancel(cancel);
  StabiliseResult stab = stabilise_stack(std::move(frames), params.stabilise);
  stages.push_back(stab.report.to_json());
  frames = std::move(stab.frames);

  if (params.method == "dog") {
    report_progress(0.3, "dog_baseline");
    check_cancel(cancel);
    DogResult dog = dog_index_map(frames, params.dog);
    stages.push_back(dog.report.to_json());
    result.all_in_focus = dog.all_in_focus;
    result.index = dog.index;
    result.confidence = dog.confidence;
  } else {
    report_progress(0.25, "all_in_focus");
    check_cancel(cancel);
    bool prefilter = params.aif_prefilter == "on";
    nlohmann::json prefilter_choice = {{"mode", params.aif_prefilter}};
    double sigma = -1.0;  // estimated by the stage unless the noise ratio measured it
    if (params.aif_prefilter == "auto") {
      const double ratio = noise_to_texture(frames, &sigma);
      prefilter = ratio >= params.prefilter_noise_ratio;
      prefilter_choice["noise_sigma"] = sigma;
      prefilter_choice["noise_to_texture"] = ratio;
      prefilter_choice["threshold"] = params.prefilter_noise_ratio;
    }
    prefilter_choice["prefilter"] = prefilter;
    std::string streamed_unused;
    if (streamed) {
      if (stab.model != MotionModel::identity) streamed_unused = "stabilisation warped the frames";
      else if (streamed->params.d != params.d || streamed->params.eps != params.eps ||
               streamed->params.power != params.aif_power || streamed->params.prefilter != prefilter ||
               streamed->params.coarse_d != params.coarse_d || streamed->params.scale_snr != params.scale_snr)
        streamed_unused = "made with another d, eps, aif_power, prefilter, coarse_d or scale_snr";
      else if (streamed->frames != n || streamed->image.size() != size || streamed->image.type() != CV_32FC1)
        streamed_unused = "made from another frame set";
      else if (params.coarse_d > 0 && !streamed->finished)
        streamed_unused = "its coarse tier was not computed (StreamingAllInFocus::finish)";
    }
    AllInFocusResult aif;
    if (streamed && streamed_unused.empty()) {
      aif.image = streamed->image;
      aif.evidence = streamed->evidence;
      aif.report.name = "all_in_focus";
      aif.report.model = {{"source", "accumulated while the frames arrived (eq 6.13-6.14)"}, {"d", params.d},
                          {"coarse_d", streamed->params.coarse_d}, {"scale_snr", streamed->params.scale_snr}};
      aif.report.metrics["coarse_fraction"] = streamed->coarse_fraction;
      aif.report.metrics["noise_sigma"] = streamed->noise_sigma;
    } else {
      aif = all_in_focus(frames, AllInFocusParams{params.d, params.eps, params.aif_power, prefilter, params.coarse_d,
                                                  params.scale_snr, sigma});
      if (streamed) aif.report.model["streamed_not_used"] = streamed_unused;
    }
    aif.report.model["prefilter_choice"] = prefilter_choice;
    stages.push_back(aif.report.to_json());
    result.all_in_focus = aif.image;

    report_progress(0.4, "index_maps");
    check_cancel(cancel);
    MultiScaleIndex ms = multiscale_index_maps(frames, aif.image, IndexMapParams{params.r, params.k, params.tau, params.min_contrast, params.min_rise,
                                                                    params.min_level_agreement, params.hp_prefilter,
                                                                    params.edge_keep,
                                                                    params.similarity == "absdiff" ? Similarity::absdiff : Similarity::ncc,
                                                                    params.min_evidence},
                                            aif.evidence);
    if (cv::countNonZero(ms.reliable == ms.reliable) == 0) {
      // No index agreed across scales (e.g. a textureless stack): keep the single-scale index as a
      // low-confidence guess rather than returning nothing.
      ms.reliable = ms.full_index.clone();
      ms.report.model["fallback"] = "no consistent index at any pixel; level-0 index used";
    }
    stages.push_back(ms.report.to_json());
    // Only the level-0 costs (confidence) and the reliable index (the fill and its refinement) are
    // needed from here on; the per-level maps go now rather than at the end (peak memory).
    ms.level_maps.clear();
    ms.level_maps.shrink_to_fit();
    ms.full_index.release();

    report_progress(0.7, "oversegment");
    check_cancel(cancel);
    Segmentation seg = oversegment(aif.image, params.segmentation);
    stages.push_back(seg.report.to_json());

    report_progress(0.85, "fill");
    check_cancel(cancel);
    FillResult fill = fill_index_holes(ms.reliable, seg, params.m);
    stages.push_back(fill.report.to_json());
    result.index = std::move(fill.index);  // the previous map is freed here
    seg = Segmentation{};  // the labels are not needed after the fill

    // The stack is kept until here for the refinements' focus measure, then released (about
    // 20 MB more peak on the bench's 20 × 1280×1024; its peak stays below the 400 MB budget).
    report_progress(0.9, "refine");
    check_cancel(cancel);
    // σ as the in-focus stage measured it; a stage without tiers (coarse_d = 0) did not, and a
    // streamed image made without them reports −1: then it is measured here, so the fill's noise
    // margin never goes silently to 0.
    double noise = aif.report.metrics.value("noise_sigma", -1.0);
    if (!(noise > 0.0) && (params.fill_refine > 0.0 || params.edge_refine.local_passes > 0))
      noise = stack_noise_sigma(frames);
    EdgeRefineResult holes =
        refine_filled(frames, result.index, ms.reliable, params.fill_refine, noise, params.fill_refine_z);
    stages.push_back(holes.report.to_json());
    result.index = std::move(holes.index);  // the previous map is freed here
    EdgeRefineResult edges = refine_depth_edges(frames, result.index, params.edge_refine);
    stages.push_back(edges.report.to_json());
    result.index = std::move(edges.index);  // the previous map is freed here
    EdgeRefineResult local = refine_local_edges(frames, result.index, params.edge_refine, noise);
    stages.push_back(local.report.to_json());
    result.index = std::move(local.index);  // the previous map is freed here
    EdgeRefineResult median = median_index(result.index, params.index_median);
    stages.push_back(median.report.to_json());
    result.index = std::move(median.index);  // the previous map is freed here
    // The wide quadrants after the median: on the simulator's halo 0.945 of the textured pixels
    // before the median, 0.969 after (docs/results/sweep/history-2026-12.md).
    EdgeRefineResult wide = refine_local_edges(frames, result.index, params.edge_refine, noise, true);
    stages.push_back(wide.report.to_json());
    result.index = std::move(wide.index);  // the previous map is freed here
    if (params.aif_compose == "index") {
      StageTimer compose_timer;
      result.all_in_focus = compose_at_index(frames, result.index, result.all_in_focus);
      StageReport compose;
      compose.name = "compose";
      compose.model["rule"] = "each pixel from the registered frame nearest its final index (eq 6.13's image where NaN)";
      compose.ms = compose_timer.elapsed_ms();
      stages.push_back(compose.to_json());
    }
    frames.clear();
    frames.shrink_to_fit();

    StageTimer conf_timer;
    result.confidence = confidence_map(ms.full, fill.fill_kind, aif.evidence);
    scale_confidence_by_index_spread(result.confidence, result.index, 2 * params.r + 1, params.confidence_spread);
    StageReport conf;
    conf.name = "confidence";
    conf.model["rule"] = std::string("(far cost − best cost)/far cost × {1 consistent, 0.5 plane fill, 0.25 nearest fill}") +
                         (aif.evidence.empty() ? "" : " × the in-focus weights' evidence above noise") +
                         " × exp(−(index std over (2r+1)² / confidence_spread)²)";
    conf.metrics["mean"] = cv::mean(result.confidence)[0];
    conf.ms = conf_timer.elapsed_ms();
    stages.push_back(conf.to_json());
  }

  nlohmann::json depth_info = {{"available", false}};
  const bool distances_known =
      !focus_distance_m.empty() &&
      std::none_of(focus_distance_m.begin(), focus_distance_m.end(), [](double z) { return std::isnan(z); });
  if (distances_known) {
    report_progress(0.95, "depth");
    StageTimer depth_timer;
    result.depth = index_to_depth(result.index, focus_distance_m);
    StageReport depth;
    depth.name = "depth";
    depth.model["interpolation"] = "linear in 1/z between the frames around the sub-frame index";
    depth.ms = depth_timer.elapsed_ms();
    stages.push_back(depth.to_json());
    depth_info = {{"available", true}};
  } else {
    depth_info["reason"] = "focus distances unknown for some frames";
  }

  report_progress(1.0, "done");
  result.report = {{"method", params.method},
                   {"frames", n},
                   {"size", {size.width, size.height}},
                   {"parameters", to_json(params)},
                   {"depth", depth_info},
                   {"index_definition",
                    "sharpest frame in a small XYT tube at (x, y) (the thesis's first definition)"}};
  finish_report(result.report, "sweep", std::move(stages), total.elapsed_ms());
  return result;
}

}  // namespace psfcam::pipeline::sweep
