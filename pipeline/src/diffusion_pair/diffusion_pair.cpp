// One diffusion pair end to end: reflection fit → diffusion-size search → depth (eq 5.4), with the
// choices made and the time taken in a report.
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numbers>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <vector>

#include "psfcam/optics/thin_lens.hpp"
#include "psfcam/pipeline/blur_search.hpp"
#include "psfcam/pipeline/confidence_calibration.hpp"
#include "psfcam/pipeline/param_table.hpp"
#include "psfcam/pipeline/presets.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

using Clock = std::chrono::steady_clock;
constexpr double kDeg = std::numbers::pi / 180.0;

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Largest field angle in the frame: the corner farthest from the principal point.
double max_field_angle(const optics::DiffuserCamera& cam, cv::Size size) {
  double best = 0.0;
  for (double x : {0.0, size.width - 1.0})
    for (double y : {0.0, size.height - 1.0}) best = std::max(best, optics::field_angle_rad(cam, x, y));
  return best;
}

nlohmann::json stats(const cv::Mat& m) {
  std::vector<float> v;
  v.reserve(m.total());
  for (int y = 0; y < m.rows; ++y) {
    const float* r = m.ptr<float>(y);
    for (int x = 0; x < m.cols; ++x)
      if (std::isfinite(r[x])) v.push_back(r[x]);
  }
  nlohmann::json j;
  j["valid_fraction"] = m.total() ? static_cast<double>(v.size()) / static_cast<double>(m.total()) : 0.0;
  if (v.empty()) return j;
  // Quantiles by selection, O(n) (sorting a megapixel map three times cost ~0.3 s), in increasing
  // order: each selection leaves the larger values after its place, so the next searches only
  // those, and the minimum and maximum lie in the first and last parts.
  const auto place = [&v](double p) {
    return v.begin() + static_cast<std::ptrdiff_t>(p * static_cast<double>(v.size() - 1));
  };
  auto from = v.begin();
  const auto select = [&](double p) {
    const auto k = place(p);
    std::nth_element(from, k, v.end());
    from = k;
    return *k;
  };
  const float p05 = select(0.05);
  j["min"] = *std::min_element(v.begin(), place(0.05) + 1);
  j["p05"] = p05;
  j["median"] = select(0.5);
  j["p95"] = select(0.95);
  j["max"] = *std::max_element(place(0.95), v.end());
  return j;
}

double number(const nlohmann::json& obj, const char* key, const std::string& where, double fallback) {
  if (!obj.is_object() || !obj.contains(key) || obj.at(key).is_null()) return fallback;
  const auto& v = obj.at(key);
  if (!v.is_number()) throw PipelineError(where + "." + key, "expected a number");
  return v.get<double>();
}

double positive(const nlohmann::json& obj, const char* key, const std::string& where, double fallback) {
  const double v = number(obj, key, where, fallback);
  if (!(v > 0.0) || !std::isfinite(v)) throw PipelineError(where + "." + key, "expected a positive number");
  return v;
}

}  // namespace

namespace {

void validate_pair_inputs(const cv::Mat& clear, const cv::Mat& diffused, const DiffusionPairConfig& config) {
  if (clear.empty()) throw PipelineError("clear", "the clear image is empty");
  if (diffused.size() != clear.size() || diffused.channels() != clear.channels()) {
    throw PipelineError("diffused", "the diffused image must have the clear image's size and channels (" +
                                        std::to_string(clear.cols) + "x" + std::to_string(clear.rows) + ")");
  }
  if (clear.depth() != CV_32F || diffused.depth() != CV_32F) {
    throw PipelineError("clear", "expected CV_32F images scaled to 0..1");
  }
  if (clear.cols < 16 || clear.rows < 16)
    throw PipelineError("clear", "images must be at least 16x16 pixels");
  try {
    optics::validate(config.camera);
  } catch (const std::invalid_argument& e) {
    throw PipelineError("camera", e.what());
  }
  if (!(config.diffuser.angle_rad > 0.0)) throw PipelineError("diffuser.angle_deg", "must be positive");
  if (config.hypotheses < 2) throw PipelineError("hypotheses", "at least 2 diffusion sizes are needed");
  if (config.size_range != "auto" && config.size_range != "full")
    throw PipelineError("size_range", "expected \"auto\" or \"full\"");
  if (config.work_scale != 1 && config.work_scale != 2) throw PipelineError("work_scale", "expected 1 or 2");
  if (config.depth_min_mm < 0.0) throw PipelineError("depth_min_mm", "must be ≥ 0");
  if (config.depth_max_mm != 0.0 && !(config.depth_max_mm > config.depth_min_mm)) {
    throw PipelineError("depth_max_mm", "must be larger than depth_min_mm (or 0 for max_size_px)");
  }
}

// The largest diffusion size (px) a search may reach, as the coded modes bound their blur sizes.
constexpr double kMaxDiffusionSizePx = 200.0;

// The diffusion sizes to search: those the depth range produces anywhere in the frame (eq 5.3).
std::vector<double> sizes_to_search(const DiffusionPairConfig& config, cv::Size size,
                                    nlohmann::json& report) {
  // ---- which sizes to search: those the depth range produces anywhere in the frame ----
  const double alpha_max = max_field_angle(config.camera, size);
  const double s_min = optics::diffusion_size_px(config.diffuser, config.camera, config.depth_min_mm, 0.0);
  double s_max = config.max_size_px;
  std::string range_reason = "max_size_px";
  if (config.depth_max_mm > 0.0) {
    s_max = optics::diffusion_size_px(config.diffuser, config.camera, config.depth_max_mm, alpha_max);
    range_reason = "depth range at the centre and the farthest corner (eq 5.3)";
  }
  if (!(s_max > s_min)) throw PipelineError("max_size_px", "the size range to search is empty");
  // Checked before any work: the transforms are padded by three of the largest size (Gaussian), so
  // an unbounded size would ask for an unbounded frame (a 1e9 px size overflowed the padding).
  if (s_max > kMaxDiffusionSizePx) {
    throw PipelineError(config.depth_max_mm > 0.0 ? "depth_max_mm" : "max_size_px",
                        "the search would reach a diffusion size of " + std::to_string(s_max) +
                            " px; sizes beyond " + std::to_string(static_cast<int>(kMaxDiffusionSizePx)) +
                            " px are not supported");
  }
  const std::vector<double> sizes = linear_samples(s_min, s_max, config.hypotheses);
  report["preset"] = config.preset;
  report["search"] = {{"sizes_px",
                       {{"first", s_min},
                        {"last", s_max},
                        {"count", config.hypotheses},
                        {"step", (s_max - s_min) / (config.hypotheses - 1)}}},
                      {"range_from", range_reason},
                      {"depth_range_mm", {config.depth_min_mm, config.depth_max_mm}},
                      {"max_field_angle_deg", alpha_max / kDeg}};

  return sizes;
}

// A work_scale=2 search's maps brought back to the pair's size: sizes (doubled) and confidence by
// linear interpolation, the range-end mask by the nearest pixel; a dropped odd row or column
// repeats its neighbour.
DiffusionSearchResult at_full_size(DiffusionSearchResult r, cv::Size size) {
  auto up = [size](const cv::Mat& m, int interpolation) {
    cv::Mat big;
    cv::Mat out;
    cv::resize(m, big, cv::Size(2 * m.cols, 2 * m.rows), 0.0, 0.0, interpolation);
    cv::copyMakeBorder(big, out, 0, size.height - big.rows, 0, size.width - big.cols, cv::BORDER_REPLICATE);
    return out;
  };
  r.size_px = up(r.size_px, cv::INTER_LINEAR) * 2.0;
  r.confidence = up(r.confidence, cv::INTER_LINEAR);
  r.at_range_end = up(r.at_range_end, cv::INTER_NEAREST);
  r.noise_sigma *= 2.0;
  r.highpass_outer_px *= 2.0;
  return r;
}

// report.search.sizes_px from a work_scale=2 search, in the pair's own pixels.
void sizes_report_at_full_size(nlohmann::json& sizes) {
  for (const char* key : {"first", "last"})
    if (sizes.contains(key)) sizes[key] = 2.0 * sizes[key].get<double>();
  if (sizes.contains("outside_costed"))
    for (auto& s : sizes["outside_costed"]) s = 2.0 * s.get<double>();
  if (sizes.contains("full"))
    for (const char* key : {"first", "last"}) sizes["full"][key] = 2.0 * sizes["full"][key].get<double>();
}

// The search over the sizes size_range leaves of the full range's `sp.sizes_px` (the coarse pass
// first when it is auto), with report.search saying what was searched and why; with work_scale 2
// on the pair reduced 2×.
DiffusionSearchResult search_sizes(const cv::Mat& grey1, const cv::Mat& grey2, const std::string& size_range,
                                   DiffusionSearchParams sp, nlohmann::json& report,
                                   const ProgressFn& progress, const std::atomic<bool>* cancel,
                                   int work_scale = 1) {
  // the noise σ once, for the coarse pass and the search
  if (sp.noise_sigma < 0.0) sp.noise_sigma = estimate_noise_sigma(grey1);
  if (work_scale == 2) {
    DiffusionSearchResult half = search_sizes(half_size(grey1), half_size(grey2), size_range,
                                              halved_params(sp), report, progress, cancel);
    sizes_report_at_full_size(report["search"]["sizes_px"]);
    report["search"]["work_scale"] = {
        {"scale", 2},
        {"note", "the search ran on the pair reduced 2x; size_range.measured is in that image's px"}};
    return at_full_size(std::move(half), grey1.size());
  }
  const std::vector<double> full = sp.sizes_px;
  const SizeRange range = choose_size_range(grey1, grey2, full, sp, size_range, cancel);
  sp.sizes_px = range.sizes_px;
  sp.outside_sizes_px = range.outside_sizes_px;
  sp.mean_weights = range.mean_weights;
  sp.open_below = range.open_below;
  sp.open_above = range.open_above;
  sp.pad_for_size_px = full.back();
  DiffusionSearchResult search = estimate_diffusion_sizes(grey1, grey2, sp, progress, cancel);
  nlohmann::json& sizes = report["search"]["sizes_px"];
  sizes["first"] = range.sizes_px.front();
  sizes["last"] = range.sizes_px.back();
  sizes["count"] = range.sizes_px.size();
  sizes["narrowed"] = range.narrowed;
  sizes["outside_costed"] = range.outside_sizes_px;
  sizes["full"] = {{"first", full.front()}, {"last", full.back()}, {"count", full.size()}};
  report["search"]["size_range"] = {{"mode", size_range},
                                    {"narrowed", range.narrowed},
                                    {"criterion", range.criterion},
                                    {"measured", range.measured},
                                    {"outside_fraction", search.outside_fraction}};
  return search;
}

// The reflection off the diffuser removed from the diffused image (§5.3.1), or the image as given.
cv::Mat correct_reflection(const cv::Mat& clear, const cv::Mat& diffused, const DiffusionPairConfig& config,
                           DiffusionPairResult& out) {
  nlohmann::json& report = out.report;
  // ---- reflections ----
  cv::Mat corrected = diffused;
  if (config.correct_reflection) {
    out.reflection = estimate_reflection(clear, diffused, config.reflection_b);
    corrected = remove_reflection(diffused, out.reflection);
    report["reflection"] = {{"a", out.reflection.a},
                            {"b", out.reflection.b},
                            {"model", "F2' = a*F2 + b, a and b shared by the colour channels"},
                            {"method", out.reflection.method},
                            {"equations", out.reflection.samples}};
  } else {
    report["reflection"] = {{"a", 1.0}, {"b", 0.0}, {"method", "none"}};
  }
  return corrected;
}

// report.json's model_order: the sizes searched, the diffuser profile, the reflection and the
// noise level, each with what decided it.
nlohmann::json diffusion_model_order(const nlohmann::json& report) {
  nlohmann::json out = nlohmann::json::array();
  const nlohmann::json& search = report.at("search");
  const nlohmann::json range = search.value("size_range", nlohmann::json::object());
  nlohmann::json measured = range.value("measured", nlohmann::json::object());
  measured["at_range_end_fraction"] = report["quality"].value("at_range_end_fraction", 0.0);
  measured["outside_fraction"] = range.value("outside_fraction", 0.0);
  out.push_back(model_decision("sizes", search.at("sizes_px"),
                               search.value("range_from", "") + "; " + range.value("criterion", ""),
                               measured));
  out.push_back(model_decision("profile", report["diffuser"].value("profile", ""),
                               report["diffuser"].value("profile_from", ""),
                               report["diffuser"].value("profile_choice", nlohmann::json::object())));
  const nlohmann::json& refl = report.at("reflection");
  out.push_back(model_decision("reflection", {{"a", refl.value("a", 1.0)}, {"b", refl.value("b", 0.0)}},
                               refl.value("method", "none") == "none" ? "correct_reflection=false"
                                                                      : "fitted: " + refl.value("method", ""),
                               {{"equations", refl.value("equations", 0)}}));
  out.push_back(model_decision("noise", search.value("noise_sigma", 0.0),
                               search.value("noise_sigma_from", ""), nlohmann::json::object()));
  return out;
}

// The search's and the maps' figures in the report, and the three stages' entries.
nlohmann::json describe_result(const DiffusionPairConfig& config, const DiffusionSearchResult& search,
                               double t_reflection, double t_search, double t_depth,
                               DiffusionPairResult& out) {
  nlohmann::json& report = out.report;
  report["search"]["highpass"] = {{"kind", "difference of Gaussians"},
                                  {"inner_px", config.highpass_inner_px},
                                  {"outer_px", search.highpass_outer_px}};
  report["search"]["window_radius_px"] = config.window_radius_px;
  report["search"]["noise_sigma"] = search.noise_sigma;
  report["search"]["noise_sigma_from"] =
      config.noise_sigma >= 0.0 ? "given" : "estimated from the clear image";
  report["search"]["fft_size"] = {search.fft_size.width, search.fft_size.height};
  report["search"]["fft_threads"] = search.fft_threads;
  report["search"]["mean_min_energy"] = search.mean_min_energy;
  report["search"]["subsample"] = "parabola through the arg-min and its neighbours";
  nlohmann::json quality[3];  // the three maps' figures, side by side
  const cv::Mat* maps[3] = {&out.size_px, &out.depth_mm, &out.confidence};
  cv::parallel_for_(cv::Range(0, 3), [&](const cv::Range& r) {
    for (int i = r.start; i < r.end; ++i) quality[i] = stats(*maps[i]);
  });
  report["quality"] = {{"size_px", std::move(quality[0])},
                       {"depth_mm", std::move(quality[1])},
                       {"confidence", std::move(quality[2])},
                       {"at_range_end_fraction", static_cast<double>(cv::countNonZero(search.at_range_end)) /
                                                     static_cast<double>(search.at_range_end.total())},
                       {"min_confidence", config.min_confidence}};
  return nlohmann::json::array(
      {StageReport{"reflection", 1e3 * t_reflection, nlohmann::json::object(), report["reflection"]}
           .to_json(),
       StageReport{"diffusion_search",
                   1e3 * t_search,
                   {{"noise_sigma", search.noise_sigma},
                    {"at_range_end_fraction", report["quality"]["at_range_end_fraction"]}},
                   {{"sizes_px", report["search"].value("sizes_px", nlohmann::json())},
                    {"highpass", report["search"]["highpass"]}}}
           .to_json(),
       StageReport{"depth",
                   1e3 * t_depth,
                   {{"min_confidence", config.min_confidence}},
                   {{"rule", "size below min_confidence is unknown (NaN); depth from the diffuser geometry"}}}
           .to_json()});
}

// The breakdown maps (docs/results/breakdown/): as texture contrast falls, the share of pixels
// whose best size sits at an end of the searched range rises (1.6 % on the cards at full contrast,
// 8.5 % at 3 %, where 3 % of the pixels are right) and ever more pixels fall below min_confidence.
constexpr double kMaxAtRangeEnd = 0.05;

Regime diffusion_regime(double at_range_end_fraction, const cv::Mat& depth_mm) {
  Regime regime;
  regime.measured["calibration"] = "in_range";  // one table for every regime
  regime.measured["at_range_end_fraction"] = at_range_end_fraction;
  const double known = depth_mm.empty() ? 0.0
                                        : static_cast<double>(cv::countNonZero(depth_mm == depth_mm)) /
                                              static_cast<double>(depth_mm.total());
  regime.measured["known_fraction"] = known;
  char text[200];
  if (at_range_end_fraction > kMaxAtRangeEnd) {
    std::snprintf(
        text, sizeof text,
        "%.0f %% of the pixels' best size is at an end of the searched range (above %.0f %%): depths "
        "outside the range, or too little texture",
        100.0 * at_range_end_fraction, 100.0 * kMaxAtRangeEnd);
    regime.reasons.emplace_back(text);
  }
  if (known < 0.5) {
    std::snprintf(text, sizeof text,
                  "depth is known at %.0f %% of the pixels (the rest is below min_confidence)",
                  100.0 * known);
    regime.reasons.emplace_back(text);
  }
  return regime;
}

// The method, the diffuser (and where its profile came from) and the camera, in the report.
void describe_setup(const DiffusionPairConfig& config, nlohmann::json& report) {
  report["method"] = "depth from diffusion (thesis ch. 5, eq 5.7-5.9, depth by eq 5.4)";
  report["diffuser"] = {{"profile", optics::to_string(config.diffuser.profile)},
                        {"angle_deg", config.diffuser.angle_rad / kDeg},
                        {"angle_convention", config.diffuser.profile == optics::DiffuserProfile::kGaussian
                                                 ? "standard deviation of the scatter angle"
                                                 : "half-angle of the scatter cone"},
                        {"distance_mm", config.camera.diffuser_distance_mm},
                        {"profile_from", config.profile_from}};
  report["camera"] = {{"lens_sensor_mm", config.camera.lens_sensor_mm},
                      {"pixel_pitch_mm", config.camera.pixel_pitch_mm},
                      {"principal_point_px", {config.camera.principal_x_px, config.camera.principal_y_px}}};
}

}  // namespace

namespace {

DiffusionPairResult run_one_profile(const cv::Mat& clear, const cv::Mat& diffused,
                                    const DiffusionPairConfig& config, const ProgressFn& progress,
                                    const std::atomic<bool>* cancel) {
  const auto t_start = Clock::now();
  validate_pair_inputs(clear, diffused, config);
  DiffusionPairResult out;
  nlohmann::json& report = out.report;
  describe_setup(config, report);
  const std::vector<double> sizes = sizes_to_search(config, clear.size(), report);
  DiffusionSearchParams sp;
  sp.profile = config.diffuser.profile;
  sp.sizes_px = sizes;
  sp.highpass_inner_px = config.highpass_inner_px;
  sp.highpass_outer_px = config.highpass_outer_px;
  sp.window_radius_px = config.window_radius_px;
  sp.noise_sigma = config.noise_sigma;
  sp.fft_threads = config.fft_threads;

  auto t0 = Clock::now();
  const cv::Mat corrected = correct_reflection(clear, diffused, config, out);
  const double t_reflection = seconds_since(t0);
  if (progress) progress(0.05, "reflection");

  cv::Mat grey1;
  cv::Mat grey2;
  if (clear.channels() == 3) {
    cv::cvtColor(clear, grey1, cv::COLOR_BGR2GRAY);
    cv::cvtColor(corrected, grey2, cv::COLOR_BGR2GRAY);
  } else {
    grey1 = clear;
    grey2 = corrected;
  }

  // ---- search ----
  t0 = Clock::now();
  const ProgressFn search_progress = [&progress](double f, const std::string& stage) {
    if (progress) progress(0.05 + 0.9 * f, stage);
  };
  DiffusionSearchResult search =
      search_sizes(grey1, grey2, config.size_range, sp, report, search_progress, cancel, config.work_scale);
  const double t_search = seconds_since(t0);

  // ---- depth ----
  t0 = Clock::now();
  out.confidence = search.confidence;
  out.size_px = search.size_px;
  const cv::Mat unknown = out.confidence < config.min_confidence;
  out.size_px.setTo(std::numeric_limits<float>::quiet_NaN(), unknown);
  out.depth_mm = optics::depth_map_from_diffusion_sizes(config.diffuser, config.camera, out.size_px);
  const double t_depth = seconds_since(t0);
  if (progress) progress(1.0, "depth");

  nlohmann::json stages = describe_result(config, search, t_reflection, t_search, t_depth, out);
  StageTimer calibration_timer;
  nlohmann::json calibration = {{"calibrated", false},
                                {"meaning", "the raw score (calibrate_confidence=false)"}};
  Regime regime = diffusion_regime(report["quality"]["at_range_end_fraction"].get<double>(), out.depth_mm);
  if (config.calibrate_confidence) {
    const ConfidenceCalibration& table = confidence_calibration("diffusion_pair");
    // Summarised over the pixels whose depth is known.
    const ConfidenceSummary summary = calibrate_confidence(out.confidence, table, ~unknown);
    calibration = calibration_report(summary, table);
    calibration["unknown_rule"] = "depth is unknown where the raw score is below min_confidence";
    add_confidence_rule(regime, summary);
  }
  report["regime"] = regime.to_json();
  report["model_order"] = diffusion_model_order(report);
  stages.push_back(StageReport{"calibrate_confidence", calibration_timer.elapsed_ms(),
                               nlohmann::json::object(), calibration}
                       .to_json());
  finish_report(report, "diffusion_pair", stages, 1e3 * seconds_since(t_start));
  report["width"] = clear.cols;
  report["height"] = clear.rows;
  return out;
}

}  // namespace

DiffusionPairResult run_diffusion_pair(const cv::Mat& clear, const cv::Mat& diffused,
                                       const DiffusionPairConfig& config, const ProgressFn& progress,
                                       const std::atomic<bool>* cancel) {
  if (!config.choose_profile) return run_one_profile(clear, diffused, config, progress, cancel);
  // The rig does not say which profile its diffuser has: both have one parameter, the size, so
  // the one whose best sizes explain the pair better (the lower mean residual energy) is kept.
  DiffusionPairResult runs[2];
  const optics::DiffuserProfile profiles[2] = {optics::DiffuserProfile::kGaussian,
                                               optics::DiffuserProfile::kPillbox};
  for (int i = 0; i < 2; ++i) {
    DiffusionPairConfig c = config;
    c.choose_profile = false;
    c.diffuser.profile = profiles[i];
    const ProgressFn half = [&progress, i](double f, const std::string& stage) {
      if (progress) progress(0.5 * (i + f), stage);
    };
    runs[i] = run_one_profile(clear, diffused, c, half, cancel);
  }
  const double e_gauss = runs[0].report["search"].value("mean_min_energy", 0.0);
  const double e_pill = runs[1].report["search"].value("mean_min_energy", 0.0);
  DiffusionPairResult& kept = e_pill < e_gauss ? runs[1] : runs[0];
  const DiffusionPairResult& other = e_pill < e_gauss ? runs[0] : runs[1];
  nlohmann::json& report = kept.report;
  report["diffuser"]["profile_choice"] = {
      {"gaussian_mean_residual", e_gauss},
      {"pillbox_mean_residual", e_pill},
      {"rule", "the profile whose best sizes leave the lower mean residual energy (eq 5.8's minimum)"}};
  report["model_order"] = diffusion_model_order(report);
  report["total_ms"] = report.value("total_ms", 0.0) + other.report.value("total_ms", 0.0);
  return std::move(kept);
}

namespace {

// Where diffuser_from takes the profile from; `choose` where nothing says (run_diffusion_pair then
// searches with both profiles).
std::string profile_source(const nlohmann::json& dj, const nlohmann::json& params, bool& choose) {
  choose = false;
  if (params.contains("diffuser")) return "params.diffuser";
  if (dj.contains("profile")) return "rig.diffuser.profile";
  if (dj.contains("fwhm_deg")) return "rig.diffuser.fwhm_deg (a FWHM rates a gaussian)";
  choose = true;
  return "not given: the profile whose best sizes leave the lower mean residual (both searched)";
}

// The diffuser: params.diffuser ("gaussian:20deg") overrides the rig's section `dj`.
optics::Diffuser diffuser_from(const nlohmann::json& dj, const nlohmann::json& params) {
  optics::Diffuser d;
  if (params.contains("diffuser")) {
    if (!params.at("diffuser").is_string())
      throw PipelineError("params.diffuser", "expected e.g. \"gaussian:20deg\"");
    try {
      d = optics::parse_diffuser(params.at("diffuser").get<std::string>(), "params.diffuser");
    } catch (const std::invalid_argument& e) {
      throw PipelineError("params.diffuser", e.what());
    }
  } else {
    if (!dj.is_object() || dj.empty())
      throw PipelineError("rig.diffuser", "the rig profile has no diffuser section");
    try {
      d.profile = optics::parse_diffuser_profile(dj.value("profile", std::string("gaussian")),
                                                 "rig.diffuser.profile");
    } catch (const std::invalid_argument& e) {
      throw PipelineError("rig.diffuser.profile", e.what());
    }
    if (dj.contains("fwhm_deg")) {
      if (d.profile != optics::DiffuserProfile::kGaussian) {
        throw PipelineError("rig.diffuser.fwhm_deg", "FWHM is only defined for a gaussian diffuser");
      }
      d.angle_rad = positive(dj, "fwhm_deg", "rig.diffuser", 0.0) * kDeg / optics::kGaussianFwhmPerStd;
    } else {
      d.angle_rad = positive(dj, "angle_deg", "rig.diffuser", std::nan("")) * kDeg;
    }
    if (d.angle_rad >= 80.0 * kDeg) throw PipelineError("rig.diffuser.angle_deg", "must be below 80 degrees");
  }
  return d;
}

}  // namespace

// Every key a diffusion_pair request may carry; any other is refused by name.
// clang-format off
const std::vector<std::string> kDiffusionPairKeys = {
    "preset", "diffuser", "diffuser_distance_mm", "lens_sensor_mm", "focus_distance_mm",
    "principal_x_px", "principal_y_px", "depth_min_mm", "depth_max_mm", "max_size_px",
    "hypotheses", "size_range", "work_scale", "window_radius_px", "highpass_inner_px",
    "highpass_outer_px", "noise_sigma", "reflection_b", "min_confidence", "fft_threads",
    "correct_reflection", "calibrate_confidence"};
// clang-format on

DiffusionPairConfig config_from_rig(const nlohmann::json& rig, const nlohmann::json& given,
                                    cv::Size image_size, double focus_distance_mm) {
  if (!rig.is_object()) throw PipelineError("rig", "expected a rig profile object");
  if (!given.is_object() && !given.is_null()) throw PipelineError("params", "expected an object");
  const nlohmann::json params = apply_preset("diffusion_pair", given);
  check_known_keys(params, "diffusion_pair", kDiffusionPairKeys);
  DiffusionPairConfig c;
  c.preset = params["preset"];
  const nlohmann::json optics_j = rig.value("optics", nlohmann::json::object());
  const double f_mm = positive(optics_j, "focal_length_mm", "rig.optics", std::nan(""));
  const double pitch_um = positive(optics_j, "pixel_pitch_um", "rig.optics", std::nan(""));

  const nlohmann::json dj = rig.value("diffuser", nlohmann::json::object());
  c.diffuser = diffuser_from(dj, params);
  c.profile_from = profile_source(dj, params, c.choose_profile);
  const double u_mm = positive(params, "diffuser_distance_mm", "params",
                               number(dj, "distance_mm", "rig.diffuser", std::nan("")));
  if (!std::isfinite(u_mm))
    throw PipelineError("rig.diffuser.distance_mm", "the diffuser distance is missing");
  c.camera.diffuser_distance_mm = u_mm;
  c.camera.pixel_pitch_mm = pitch_um * 1e-3;

  // V: given, or the thin lens focused at the frame's focus distance, or at the diffuser plane
  double v_mm = number(params, "lens_sensor_mm", "params", 0.0);
  if (v_mm == 0.0) {
    const double focus_mm =
        positive(params, "focus_distance_mm", "params", focus_distance_mm > 0.0 ? focus_distance_mm : u_mm);
    try {
      v_mm = optics::lens_sensor_for_focus_mm(f_mm, focus_mm * 1e-3);
    } catch (const std::invalid_argument& e) {
      throw PipelineError("params.focus_distance_mm", e.what());
    }
  }
  if (!(v_mm > 0.0)) throw PipelineError("params.lens_sensor_mm", "expected a positive number");
  c.camera.lens_sensor_mm = v_mm;
  c.camera.principal_x_px = number(params, "principal_x_px", "params", (image_size.width - 1) / 2.0);
  c.camera.principal_y_px = number(params, "principal_y_px", "params", (image_size.height - 1) / 2.0);

  c.depth_min_mm = number(params, "depth_min_mm", "params", c.depth_min_mm);
  c.depth_max_mm = number(params, "depth_max_mm", "params", c.depth_max_mm);
  c.max_size_px = positive(params, "max_size_px", "params", c.max_size_px);
  c.hypotheses = static_cast<int>(number(params, "hypotheses", "params", c.hypotheses));
  if (params.contains("size_range")) {
    c.size_range = read_string("params.size_range", params.at("size_range"));
    if (c.size_range != "auto" && c.size_range != "full")
      throw PipelineError("params.size_range", "expected \"auto\" or \"full\"");
  }
  c.window_radius_px = static_cast<int>(number(params, "window_radius_px", "params", c.window_radius_px));
  c.work_scale = static_cast<int>(number(params, "work_scale", "params", c.work_scale));
  if (c.work_scale != 1 && c.work_scale != 2) throw PipelineError("params.work_scale", "expected 1 or 2");
  c.highpass_inner_px = number(params, "highpass_inner_px", "params", c.highpass_inner_px);
  c.highpass_outer_px = number(params, "highpass_outer_px", "params", c.highpass_outer_px);
  c.noise_sigma = number(params, "noise_sigma", "params", c.noise_sigma);
  c.reflection_b = number(params, "reflection_b", "params", c.reflection_b);
  c.min_confidence = number(params, "min_confidence", "params", c.min_confidence);
  c.fft_threads = static_cast<int>(number(params, "fft_threads", "params", c.fft_threads));
  if (params.contains("correct_reflection")) {
    if (!params.at("correct_reflection").is_boolean()) {
      throw PipelineError("params.correct_reflection", "expected true or false");
    }
    c.correct_reflection = params.at("correct_reflection").get<bool>();
  }
  if (params.contains("calibrate_confidence"))
    c.calibrate_confidence = read_bool("params.calibrate_confidence", params.at("calibrate_confidence"));
  if (c.hypotheses < 2 || c.hypotheses > 1000) throw PipelineError("params.hypotheses", "expected 2..1000");
  if (c.window_radius_px < 0 || c.window_radius_px > 200)
    throw PipelineError("params.window_radius_px", "expected 0..200");
  if (c.fft_threads < 1 || c.fft_threads > 64) throw PipelineError("params.fft_threads", "expected 1..64");
  return c;
}

}  // namespace psfcam::pipeline::diffusion
