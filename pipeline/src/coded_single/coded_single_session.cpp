// coded_single: deblur one exposure through a coded aperture at a given or searched blur size.
#include <algorithm>
#include <chrono>
#include <cmath>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/coded/coded_runs.hpp"
#include "psfcam/pipeline/coded/deconvolution.hpp"
#include "psfcam/pipeline/coded/prior_fit.hpp"
#include "psfcam/pipeline/coded/session_io.hpp"
#include "psfcam/pipeline/param_table.hpp"
#include "psfcam/pipeline/presets.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {
namespace coded {

namespace {

// report.json's model_order: the blur (given, or the searched hypothesis the evidence chose) and
// the prior.
nlohmann::json single_model_order(const nlohmann::json& report) {
  nlohmann::json out = nlohmann::json::array();
  if (report.value("blur_source", "") == "searched") {
    const nlohmann::json& search = report.at("search");
    out.push_back(model_decision(
        "blur", report.at("blur_px"), search.value("criterion", ""),
        {{"hypotheses", search.value("hypotheses_used", 0)},
         {"energy_min", *std::min_element(search.at("energy").begin(), search.at("energy").end())}}));
  } else {
    out.push_back(model_decision("blur", report.at("blur_px"), "given (blur_px)", nlohmann::json::object()));
  }
  out.push_back(prior_decision(report.at("prior")));
  return out;
}

// A known blur: one deconvolution at blur_px.
cv::Mat deblur_known(const CodedInput& in, const nlohmann::json& p, DeblurSettings s,
                     const PriorChoice& prior, const StageTimer& stage_timer, nlohmann::json& report,
                     nlohmann::json& stages) {
  cv::Mat out;
  const double b = read_number("params.blur_px", p["blur_px"]);
  if (!(std::abs(b) <= 200)) throw PipelineError("params.blur_px", "expected |blur| <= 200 px");
  const cv::Mat psf = pattern_psf(in.transmittance, b);
  s.prior_fit_band_hi = flat_otf_frequency(psf);
  Deblurrer d(in.image, std::max(psf.rows, psf.cols), s);
  out = d.deblur(psf);
  report["prior"] = prior_report(prior, d.prior(), d.prior_fit().has_value(),
                                 d.prior_fit() ? d.prior_fit()->to_json() : nlohmann::json());
  report["blur_px"] = b;
  report["blur_source"] = "given";
  stages.push_back(
      StageReport{"deblur", stage_timer.elapsed_ms(), {{"blur_px", b}}, {{"method", to_string(s.method)}}}
          .to_json());
  return out;
}

// An unknown blur: the Gaussian evidence over `hypotheses` blurs in blur_range picks it, then the
// chosen method deblurs at it.
cv::Mat deblur_searched(const CodedInput& in, const nlohmann::json& p, const DeblurSettings& s,
                        const PriorChoice& prior, const StageTimer& stage_timer, nlohmann::json& report,
                        nlohmann::json& stages) {
  cv::Mat out;
  const auto [lo, hi] = parse_range(p["blur_range"], "params.blur_range");
  const int n = p.contains("hypotheses") ? read_int("params.hypotheses", p["hypotheses"]) : 20;
  if (n < 1 || n > 500) throw PipelineError("params.hypotheses", "expected 1..500");
  std::vector<double> blurs;
  for (int i = 0; i < n; ++i) blurs.push_back(n == 1 ? lo : lo + (hi - lo) * i / (n - 1));
  DeblurSettings search = s;
  search.method = DeblurMethod::kWienerPrior;  // the evidence is defined by the Gaussian model
  // the prior is fitted below the flat band of the largest blur searched
  const double widest = std::abs(lo) > std::abs(hi) ? lo : hi;
  search.prior_fit_band_hi = flat_otf_frequency(pattern_psf(in.transmittance, widest));
  BlurSearch r = deblur_search(in.image, in.transmittance, blurs, search);
  report["prior"] = prior_report(prior, r.prior, r.prior_fit.has_value(),
                                 r.prior_fit ? r.prior_fit->to_json() : nlohmann::json());
  DeblurSettings chosen = s;
  chosen.prior = r.prior;
  chosen.fit_prior = false;  // the search's fitted prior, not a second fit
  out = s.method == DeblurMethod::kWienerPrior
            ? r.deblurred
            : deblur(in.image, pattern_psf(in.transmittance, r.best_blur_px), chosen);
  report["blur_px"] = r.best_blur_px;
  report["blur_source"] = "searched";
  report["search"] = {
      {"criterion", "Gaussian evidence under the 1/f prior: mean |F|²/(A|K|²+σ²) + log(A|K|²+σ²)"},
      {"hypotheses_used", n},
      {"blur_px", r.blur_px},
      {"energy", r.energy}};
  stages.push_back(
      StageReport{"blur_search_and_deblur",
                  stage_timer.elapsed_ms(),
                  {{"blur_px", r.best_blur_px}, {"hypotheses", n}},
                  {{"criterion", report["search"]["criterion"]}, {"method", to_string(s.method)}}}
          .to_json());
  return out;
}

}  // namespace

nlohmann::json run_coded_single(const CodedInput& in, const CodedRunContext& ctx,
                                const std::filesystem::path& out_dir) {
  if (in.image.empty() || in.image.type() != CV_32FC1) throw PipelineError("image", "expected a grey image");
  if (in.transmittance.empty()) throw PipelineError("apertures", "no aperture pattern for the frame");
  const auto t0 = std::chrono::steady_clock::now();
  const nlohmann::json p = apply_preset("coded_single", ctx.params);
  check_known_keys(p, "coded_single",
                   {"preset", "blur_px", "blur_range", "hypotheses", "method", "lambda", "rl_iterations",
                    "prior_scale", "prior_alpha", "sigma", "gain_db", "focus_distance_m"});
  DeblurSettings s;
  s.sigma = ctx.sigma;
  if (p.contains("method")) {
    try {
      s.method = deblur_method_from_string(read_string("params.method", p["method"]));
    } catch (const std::exception& e) {
      throw PipelineError("params.method", e.what());
    }
  }
  const PriorChoice prior = prior_choice(p);  // "auto": fitted to the frame (prior_fit.hpp)
  s.prior.scale = prior.scale;
  s.prior.alpha = prior.alpha;
  s.fit_prior = prior.fit;
  s.prior_alpha_fit = prior.alpha_fit;
  if (p.contains("lambda")) s.lambda = read_number("params.lambda", p["lambda"]);
  if (p.contains("rl_iterations")) s.rl_iterations = read_int("params.rl_iterations", p["rl_iterations"]);
  nlohmann::json report = {
      {"mode", "coded_single"},         {"preset", p["preset"]},
      {"aperture", in.pattern_id},      {"method", to_string(s.method)},
      {"light_model", ctx.light_model}, {"noise", {{"sigma", s.sigma}, {"source", ctx.sigma_source}}}};
  cv::Mat out;
  StageTimer stage_timer;
  nlohmann::json stages = nlohmann::json::array();
  if (p.contains("blur_px"))
    out = deblur_known(in, p, s, prior, stage_timer, report, stages);
  else if (p.contains("blur_range"))
    out = deblur_searched(in, p, s, prior, stage_timer, report, stages);
  else
    throw PipelineError("params.blur_px", "give blur_px (known blur) or blur_range MIN:MAX to search");
  throw_if_cancelled(ctx.cancel, "the coded single run");
  report["model_order"] = single_model_order(report);
  stage_timer.restart();
  std::filesystem::create_directories(out_dir);
  write_float_tiff(out_dir / "deblurred.tif", out);
  imageio::write_png_preview(out_dir / "deblurred.png", out, 0.0, 1.0);
  report["outputs"] = {"deblurred.tif", "deblurred.png"};
  stages.push_back(
      StageReport{"outputs", stage_timer.elapsed_ms(), {{"files", 2}}, nlohmann::json::object()}.to_json());
  finish_report(report, "coded_single", std::move(stages),
                std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  write_report(out_dir / "report.json", report);
  if (ctx.progress) ctx.progress(1.0, "coded_single done");
  return report;
}

}  // namespace coded

nlohmann::json run_coded_single_session(const RunContext& ctx) {
  using namespace coded;
  CodedSession s = load_coded_session(ctx.session_dir);
  int idx = -1;
  for (std::size_t i = 0; i < s.frames.size(); ++i)
    if (!s.frames[i].transmittance.empty()) {
      idx = static_cast<int>(i);
      break;
    }
  if (idx < 0)
    throw PipelineError("meta.json: frames[].aperture_pattern", "no frame names its aperture pattern");
  CodedRunContext rc;
  rc.params = ctx.params;
  rc.rig = s.meta.value("rig", nlohmann::json());
  rc.focus_distance_m = s.frames[idx].focus_distance_m;
  rc.sigma = frame_sigma(ctx.params, s.meta, s.frames[idx].gain_db, &rc.sigma_source);
  rc.light_model = s.light_model;
  rc.progress = ctx.progress;
  rc.cancel = ctx.cancel;
  if (!rc.params.contains("blur_px") && !rc.params.contains("blur_range") && s.meta.contains("plan") &&
      s.meta["plan"].contains("blur_range_px"))
    rc.params["blur_range"] = s.meta["plan"]["blur_range_px"];
  // The deblurred image keeps the frame's brightness (PSFs have sum 1; the aperture's light loss
  // is not undone here).
  CodedInput in{s.frames[idx].image, s.frames[idx].transmittance, s.frames[idx].pattern_id};
  const auto out = ctx.out_dir.empty() ? ctx.session_dir : ctx.out_dir;
  return run_coded_single(in, rc, out);
}

}  // namespace psfcam::pipeline
