// coded_pair: depth, all-in-focus image and confidence from two exposures through apertures A, B.
#include <chrono>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <tuple>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/coded/coded_runs.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"
#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "psfcam/pipeline/coded/prior_fit.hpp"
#include "psfcam/pipeline/coded/session_io.hpp"
#include "psfcam/pipeline/confidence_calibration.hpp"
#include "psfcam/pipeline/noise.hpp"
#include "psfcam/pipeline/param_table.hpp"
#include "psfcam/pipeline/presets.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {
namespace coded {

namespace {

// An image whose measured noise is above this multiple of the σ given is taken at its measured σ.
// On the independent suite's pairs the measurement is 0.5–0.9× the rig's σ (texture included).
constexpr double kNoiseAboveGiven = 2.0;

// The shared reader (param_table.hpp): numbers or numeric text, booleans true/false or the same text.
double number_param(const nlohmann::json& p, const std::string& key, double fallback, double lo, double hi) {
  if (!p.contains(key) || p[key].is_null()) return fallback;
  const double v = read_number("params." + key, p[key]);
  if (!between(lo, hi).contains(v)) detail::out_of_range(key, between(lo, hi).text(), p[key]);
  return v;
}

bool bool_param(const nlohmann::json& p, const std::string& key, bool fallback) {
  if (!p.contains(key) || p[key].is_null()) return fallback;
  return read_bool("params." + key, p[key]);
}

// coarse_step_px: a number (px, the fixed first-pass spacing) or "auto" (the spacing the pair
// resolves, choose_hypothesis_spacing in pair_spacing.hpp).
void set_coarse_step(const nlohmann::json& p, PairDfdSettings& s) {
  if (!p.contains("coarse_step_px") || p["coarse_step_px"].is_null()) return;
  const nlohmann::json& v = p["coarse_step_px"];
  if (v.is_string() && v.get<std::string>() == "auto") {
    s.auto_step = true;
    return;
  }
  if (!v.is_number() && !v.is_string())
    throw PipelineError("params.coarse_step_px",
                        "params.coarse_step_px must be \"auto\" or a number of px, got " + v.dump());
  try {
    s.coarse_step = number_param(p, "coarse_step_px", s.coarse_step, 0.05, 50);
  } catch (const PipelineError& e) {
    throw PipelineError("params.coarse_step_px", std::string(e.what()) + " (or \"auto\")");
  }
  s.auto_step = false;
}

struct RigLens {
  double focal_length_mm = 0, f_number = 0, pixel_pitch_um = 0;
  bool moves = false;  // focus.mechanism "lens": the lens moves, not the sensor
  bool valid() const { return focal_length_mm > 0 && f_number > 0 && pixel_pitch_um > 0; }
};

RigLens rig_lens(const nlohmann::json& rig) {
  if (!rig.is_object() || !rig.contains("optics")) return {};
  const auto& o = rig["optics"];
  const bool moves =
      rig.contains("focus") && rig["focus"].is_object() && rig["focus"].value("mechanism", "") == "lens";
  return {o.value("focal_length_mm", 0.0), o.value("f_number", 0.0), o.value("pixel_pitch_um", 0.0), moves};
}

void check_input(const CodedInput& in, const std::string& name) {
  if (in.image.empty() || in.image.type() != CV_32FC1) throw PipelineError(name, "expected a grey image");
  if (in.transmittance.empty()) throw PipelineError(name, "no aperture pattern for this image");
}

// The pair DFD settings, the prior and the noise model from the request's parameters.
struct PairSettingsChoice {
  PairDfdSettings settings;
  PriorChoice prior;
  NoiseModel noise = NoiseModel::kShot;
};

PairSettingsChoice pair_settings_from(const nlohmann::json& p) {
  PairSettingsChoice c;
  PairDfdSettings& s = c.settings;
  if (!p.contains("blur_range"))
    throw PipelineError("params.blur_range", "required: the scene's blur range MIN:MAX in px");
  std::tie(s.value_min, s.value_max) = parse_range(p["blur_range"], "params.blur_range");
  s.window_px = static_cast<int>(number_param(p, "window_px", s.window_px, 1, 255));
  if (s.window_px % 2 == 0) ++s.window_px;
  s.max_hypotheses = static_cast<int>(number_param(p, "max_hypotheses", s.max_hypotheses, 1, 500));
  set_coarse_step(p, s);
  s.fine_step = number_param(p, "fine_step_px", s.fine_step, 0.05, 50);
  s.register_pair = bool_param(p, "register", true);
  s.shift_range_px = number_param(p, "register_range_px", s.shift_range_px, 0, 64);
  // The 1/f prior's scale (A at 1 cycle/px): 1e-3 suits images of std ≈ 0.2; a scene of lower
  // contrast needs a smaller one, or the Wiener estimate amplifies noise where it has no signal.
  // "auto" fits it to the pair (prior_fit.hpp).
  c.prior = prior_choice(p);
  s.prior.scale = c.prior.scale;
  s.prior.alpha = c.prior.alpha;
  s.fit_prior = c.prior.fit;
  s.prior_alpha_fit = c.prior.alpha_fit;
  if (p.contains("noise_model")) {
    try {
      c.noise = noise_model_from_string(p["noise_model"].get<std::string>());
    } catch (const std::exception& e) {
      throw PipelineError("params.noise_model", e.what());
    }
  }
  return c;
}

// Image B's blur as a function of A's: the same (one focus setting), or through the thin lens when
// A and B were focused at different distances (the two-focal-planes baseline). `report` says which.
BlurMap blur_map_for(const CodedRunContext& ctx, const RigLens& lens, double lo, double hi,
                     nlohmann::json& report) {
  report = {{"kind", "same_focus"}};
  if (!(ctx.focus_distance_m && ctx.focus_distance_b_m &&
        std::abs(*ctx.focus_distance_b_m - *ctx.focus_distance_m) > 1e-4 * *ctx.focus_distance_m))
    return same_focus_blur_map();
  if (!lens.valid())
    throw PipelineError("rig.optics",
                        "images A and B were focused at different distances: B's blur needs the "
                        "rig's focal_length_mm, f_number and pixel_pitch_um");
  BlurMap blur_of = two_focus_blur_map(lens.focal_length_mm, lens.f_number, lens.pixel_pitch_um,
                                       *ctx.focus_distance_m, *ctx.focus_distance_b_m, lens.moves);
  report = {{"kind", "two_focus"},
            {"focus_a_m", *ctx.focus_distance_m},
            {"focus_b_m", *ctx.focus_distance_b_m},
            {"blur_range_b_px", {blur_of(lo).second, blur_of(hi).second}},
            {"model", lens.moves ? "thin lens, lens moves between A and B"
                                 : "thin lens, sensor moves: "
                                   "b_B = (s_B/s_A)·b_A + (A/pitch)·(s_B/s_A − 1)"}};
  return blur_of;
}

// depth.tif (and its preview) from the blur map through the thin lens, when the rig gives the lens.
void write_depth(const cv::Mat& blur, const RigLens& lens, double focus_distance_m,
                 const std::filesystem::path& out_dir, nlohmann::json& report) {
  const double f = lens.focal_length_mm, n = lens.f_number, pitch = lens.pixel_pitch_um;
  cv::Mat depth(blur.size(), CV_32FC1);
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x)
      depth.at<float>(y, x) =
          static_cast<float>(depth_from_blur_m(blur.at<float>(y, x), f, n, pitch, focus_distance_m));
  write_float_tiff(out_dir / "depth.tif", depth);
  imageio::write_png_preview(out_dir / "depth.png", depth, 0.0, 0.0, cv::COLORMAP_VIRIDIS);
  report["outputs"].push_back("depth.tif");
  report["depth"] = {{"focal_length_mm", f},
                     {"f_number", n},
                     {"pixel_pitch_um", pitch},
                     {"focus_distance_m", focus_distance_m},
                     {"model", "thin lens, blur = A(s−v)/v"}};
}

// The pair's passes as report stages: pair_dfd's own timing, then the writing of the outputs.
nlohmann::json pair_stages(const nlohmann::json& dfd, const nlohmann::json& report, double write_ms) {
  const nlohmann::json& t = dfd.at("timing");
  auto stage = [&](const char* name, const char* key, nlohmann::json metrics, nlohmann::json model) {
    return StageReport{name, 1e3 * t.value(key, 0.0), std::move(metrics), std::move(model)}.to_json();
  };
  return nlohmann::json::array(
      {stage("register", "register_s", nlohmann::json::object(), dfd.at("registration")),
       stage("setup", "setup_s", nlohmann::json::object(), {{"prior", report.at("prior")}}),
       stage("hypotheses", "hypotheses_s", {{"evaluated", report.at("hypotheses_used")}},
             dfd.at("hypotheses")),
       stage("refine", "refine_s", {{"confidence_mean", report.at("confidence_mean")}},
             {{"rule",
               "cubic through the 5 hypotheses around the arg-min; confidence (1 − W_min / W_runner-up) × "
               "exp(−(s/confidence_spread_px)²), s the blur's std over the window"},
              {"confidence_spread_px", dfd.value("confidence_spread_px", 0.0)},
              {"window_px", dfd.value("window_px", 0)}}),
       stage("allfocus", "allfocus_s", {{"hypotheses", t.value("allfocus_hypotheses", 0)}},
             {{"rule", "each pixel from the deblurred image at its chosen hypothesis"}}),
       StageReport{"outputs", write_ms, {{"files", report.at("outputs").size()}}, nlohmann::json::object()}
           .to_json()});
}

// The request's parameters with the preset applied; a key coded_pair does not know is refused.
nlohmann::json coded_pair_params(const CodedRunContext& ctx) {
  const nlohmann::json p = apply_preset("coded_pair", ctx.params);
  check_known_keys(p, "coded_pair",
                   {"preset", "blur_range", "window_px", "max_hypotheses", "coarse_step_px", "fine_step_px",
                    "register", "register_range_px", "prior_scale", "prior_alpha", "noise_model", "sigma",
                    "gain_db", "focus_distance_m", "focus_distance_b_m", "calibrate_confidence"});
  return p;
}

// The pair's noise: image A's σ and B's after B is scaled to A's brightness.
struct PairNoise {
  double light_ratio = 0;     // B's light relative to A's
  double measured_sigma = 0;  // Immerkær's estimate on image A
  bool measured = false;      // A is taken at its measured σ, not the σ given
};

// Sets the settings' σ of each image and says where they came from. Image B is scaled to A's
// brightness; its noise after scaling follows from the light ratio.
PairNoise set_pair_noise(const CodedInput& a, const CodedInput& b, const CodedRunContext& ctx,
                         NoiseModel noise, PairDfdSettings& s) {
  const double ma = cv::mean(a.image)[0], mb = cv::mean(b.image)[0];
  if (!(ma > 0) || !(mb > 0)) throw PipelineError("frames", "an image is black: nothing to measure");
  PairNoise n;
  n.light_ratio = mb / ma;
  // The σ given (--sigma, or the rig's gain table) is a design value; an image far noisier than it
  // (Immerkær's estimate, an upper bound on texture) is taken at its measured σ: with the design σ
  // the Wiener estimate reads the extra noise as sharpness and settles on a small blur everywhere,
  // with confidence (a simulated pair at σ 0.03 against 0.0036 given: 13 % right at a mean
  // confidence of 0.82; at its measured σ, 0.31 and out of range).
  n.measured_sigma = measured_noise_sigma(a.image);
  n.measured = n.measured_sigma > kNoiseAboveGiven * ctx.sigma;
  const double sigma = n.measured ? n.measured_sigma : ctx.sigma;
  s.sigma1 = sigma;
  s.sigma2 = effective_sigma(sigma, n.light_ratio, noise);
  return n;
}

nlohmann::json noise_report(const PairDfdSettings& s, const PairNoise& n, NoiseModel model,
                            const CodedRunContext& ctx) {
  return {{"sigma_a", s.sigma1},
          {"sigma_b", s.sigma2},
          {"source", n.measured ? "measured from image A (Immerkær), " +
                                      std::to_string(n.measured_sigma / ctx.sigma) + "× the σ given by " +
                                      ctx.sigma_source
                                : ctx.sigma_source},
          {"sigma_given", ctx.sigma},
          {"sigma_measured_a", n.measured_sigma},
          {"model", to_string(model)},
          {"light_ratio_b_over_a", n.light_ratio}};
}

// model_order's hypotheses: how many were searched and what spaced them (with "auto", the criterion
// measured: δ at the sampled d*, the threshold and the resulting count).
nlohmann::json hypotheses_decision(const nlohmann::json& h) {
  nlohmann::json measured = {{"range_px", h.value("range", nlohmann::json::array())},
                             {"coarse", h.value("coarse", 0)},
                             {"coarse_step_px", h.value("coarse_step", nlohmann::json(0.0))},
                             {"fine_added", h.value("fine_added", 0)},
                             {"fine_step_px", h.value("fine_step", 0.0)}};
  if (h.contains("spacing")) measured["spacing"] = h["spacing"];
  const std::string criterion =
      h.contains("spacing") ? h["spacing"].value("rule", "") + "; " + h.value("why", "") : h.value("why", "");
  return model_decision("hypotheses", h.value("used", 0), criterion, measured);
}

// report.json's model_order: the pair's registration, the hypotheses sampled, the prior and the
// noise level, each with what decided it.
nlohmann::json pair_model_order(const nlohmann::json& report) {
  nlohmann::json out = nlohmann::json::array();
  const nlohmann::json& dfd = report.at("dfd");
  const nlohmann::json reg = dfd.value("registration", nlohmann::json::object());
  if (reg.value("method", "none") == "none") {
    out.push_back(model_decision("registration", "none", "register=false: the pair is taken as registered",
                                 nlohmann::json::object()));
  } else {
    const nlohmann::json d = reg.value("decision", nlohmann::json::object());
    out.push_back(model_decision("registration", reg.value("shift_px", nlohmann::json::array()),
                                 d.value("rule", ""),
                                 {{"log_gain", d.value("log_gain", 0.0)},
                                  {"min_log_gain", d.value("min_log_gain", 0.0)},
                                  {"kept", d.value("kept", false)}}));
  }
  out.push_back(hypotheses_decision(dfd.value("hypotheses", nlohmann::json::object())));
  out.push_back(prior_decision(report.at("prior")));
  const nlohmann::json& noise = report.at("noise");
  out.push_back(
      model_decision("noise", {{"sigma_a", noise.value("sigma_a", 0.0)}, {"model", noise.value("model", "")}},
                     noise.value("source", ""),
                     {{"sigma_given", noise.value("sigma_given", 0.0)},
                      {"sigma_measured_a", noise.value("sigma_measured_a", 0.0)}}));
  return out;
}

// The calibrate_confidence stage: its report, the regime it measures and its time.
struct PairCalibration {
  nlohmann::json report = {
      {"calibrated", false},
      {"meaning",
       "the raw score (1 − W_min / W_runner-up) × the window's flatness (calibrate_confidence=false)"}};
  Regime regime;
  double ms = 0;
};

// Maps the raw confidence to the calibrated one in place unless calibrate_confidence=false.
PairCalibration calibrate_pair_confidence(const nlohmann::json& p, const CodedRunContext& ctx,
                                          double measured_sigma, cv::Mat& confidence) {
  StageTimer timer;
  PairCalibration c;
  c.regime.measured["calibration"] = "in_range";  // the pair measures no regime before the map
  c.regime.measured["sigma_measured_over_given"] = ctx.sigma > 0.0 ? measured_sigma / ctx.sigma : 0.0;
  if (bool_param(p, "calibrate_confidence", true)) {
    const ConfidenceCalibration& table = confidence_calibration("coded_pair");
    const ConfidenceSummary summary = calibrate_confidence(confidence, table);
    c.report = calibration_report(summary, table);
    add_confidence_rule(c.regime, summary);
  }
  c.ms = timer.elapsed_ms();
  return c;
}

// blur.tif, allfocus.tif and confidence.tif with their previews.
void write_pair_maps(const std::filesystem::path& out_dir, const PairDfdResult& r, double lo, double hi) {
  std::filesystem::create_directories(out_dir);
  write_float_tiff(out_dir / "blur.tif", r.value);
  write_float_tiff(out_dir / "allfocus.tif", r.allfocus);
  write_float_tiff(out_dir / "confidence.tif", r.confidence);
  imageio::write_png_preview(out_dir / "blur.png", r.value, lo, hi, cv::COLORMAP_VIRIDIS);
  imageio::write_png_preview(out_dir / "allfocus.png", r.allfocus, 0.0, 1.0);
  imageio::write_png_preview(out_dir / "confidence.png", r.confidence, 0.0, 1.0);
}

}  // namespace

nlohmann::json run_coded_pair(const CodedInput& a, const CodedInput& b, const CodedRunContext& ctx,
                              const std::filesystem::path& out_dir) {
  check_input(a, "image A");
  check_input(b, "image B");
  if (a.image.size() != b.image.size()) throw PipelineError("image B", "expected the same size as image A");
  const auto t0 = std::chrono::steady_clock::now();
  const nlohmann::json p = coded_pair_params(ctx);
  PairSettingsChoice choice = pair_settings_from(p);
  PairDfdSettings& s = choice.settings;
  const double lo = s.value_min, hi = s.value_max;
  const PairNoise noise = set_pair_noise(a, b, ctx, choice.noise, s);
  const RigLens lens = rig_lens(ctx.rig);
  nlohmann::json blur_map;
  const BlurMap blur_of = blur_map_for(ctx, lens, lo, hi, blur_map);
  auto progress = [&](double f) {
    if (ctx.progress) ctx.progress(f * 0.95, "coded_pair depth");
  };
  PairDfdResult r =
      pair_dfd(a.image, b.image, a.transmittance, b.transmittance, blur_of, s, progress, ctx.cancel);
  throw_if_cancelled(ctx.cancel, "the coded pair run");
  const PairCalibration calibration = calibrate_pair_confidence(p, ctx, noise.measured_sigma, r.confidence);
  StageTimer write_timer;
  write_pair_maps(out_dir, r, lo, hi);
  nlohmann::json report = {
      {"mode", "coded_pair"},
      {"preset", p["preset"]},
      {"apertures", {a.pattern_id, b.pattern_id}},
      {"light_model", ctx.light_model},
      {"noise", noise_report(s, noise, choice.noise, ctx)},
      {"dfd", r.report},
      {"prior", prior_report(choice.prior, r.prior, r.prior_fitted,
                             r.report.value("prior_fit", nlohmann::json()), &r.image_prior)},
      {"blur_map", blur_map},
      {"hypotheses_used", r.hypotheses.size()},
      {"hypotheses", r.hypotheses},
      {"outputs", {"blur.tif", "allfocus.tif", "confidence.tif"}}};
  report["regime"] = calibration.regime.to_json();
  report["model_order"] = pair_model_order(report);
  if (lens.valid() && ctx.focus_distance_m)
    write_depth(r.value, lens, *ctx.focus_distance_m, out_dir, report);
  report["confidence_mean"] = cv::mean(r.confidence)[0];
  nlohmann::json stages = pair_stages(r.report, report, write_timer.elapsed_ms());
  stages.insert(stages.end() - 1, StageReport{"calibrate_confidence", calibration.ms,
                                              nlohmann::json::object(), calibration.report}
                                      .to_json());
  finish_report(report, "coded_pair", std::move(stages),
                std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  write_report(out_dir / "report.json", report);
  if (ctx.progress) ctx.progress(1.0, "coded_pair done");
  return report;
}

}  // namespace coded

nlohmann::json run_coded_pair_session(const RunContext& ctx) {
  using namespace coded;
  CodedSession s = load_coded_session(ctx.session_dir);
  // Image A: the first frame showing pattern "A" (else the first frame); B likewise (else the second).
  int ia = -1, ib = -1;
  for (std::size_t i = 0; i < s.frames.size(); ++i) {
    if (s.frames[i].pattern_id == "A" && ia < 0) ia = static_cast<int>(i);
    if (s.frames[i].pattern_id == "B" && ib < 0) ib = static_cast<int>(i);
  }
  if (ia < 0 || ib < 0) {
    if (s.frames.size() < 2) throw PipelineError("frames.tif", "coded_pair needs two frames");
    ia = 0, ib = 1;
  }
  CodedRunContext rc;
  rc.params = ctx.params;
  rc.rig = s.meta.value("rig", nlohmann::json());
  rc.focus_distance_m = s.frames[ia].focus_distance_m;
  rc.focus_distance_b_m = s.frames[ib].focus_distance_m;
  rc.sigma = frame_sigma(ctx.params, s.meta, s.frames[ia].gain_db, &rc.sigma_source);
  rc.light_model = s.light_model;
  rc.progress = ctx.progress;
  rc.cancel = ctx.cancel;
  if (!rc.params.contains("blur_range") && s.meta.contains("plan") &&
      s.meta["plan"].contains("blur_range_px"))
    rc.params["blur_range"] = s.meta["plan"]["blur_range_px"];
  CodedInput a{s.frames[ia].image, s.frames[ia].transmittance, s.frames[ia].pattern_id};
  CodedInput b{s.frames[ib].image, s.frames[ib].transmittance, s.frames[ib].pattern_id};
  const auto out = ctx.out_dir.empty() ? ctx.session_dir : ctx.out_dir;
  return run_coded_pair(a, b, rc, out);
}

}  // namespace psfcam::pipeline
