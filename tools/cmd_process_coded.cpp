// `psfcam process coded-pair --input A.tif B.tif --apertures PA PB --blur-range MIN:MAX [--sigma S]
// [--rig RIG.json [--set focus_distance_m=ZA [--set focus_distance_b_m=ZB]]] --out DIR` and `psfcam process
// coded-single --input IMG --aperture P
// (--blur-px B | --blur-range MIN:MAX) --out DIR`: the coded-aperture pipelines on files. A session
// folder may be given as the single --input instead (its meta.json names the patterns).
#include <atomic>
#include <csignal>
#include <fstream>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>

#include "cli_util.hpp"
#include "commands.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/coded_runs.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"
#include "psfcam/pipeline/coded/session_io.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::tools {
namespace {

std::atomic<bool> g_cancel{false};
extern "C" void coded_on_interrupt(int) { g_cancel.store(true); }

struct CodedArgs {
  std::vector<std::string> inputs;
  std::vector<std::string> apertures;
  std::string blur_range;
  double blur_px = std::numeric_limits<double>::quiet_NaN();
  double sigma = -1;
  std::string rig;
  std::string out;
  bool lcos = false;
  std::vector<std::string> sets;
  std::string preset;
};

cv::Mat load_grey(const std::string& path) {
  cv::Mat raw;
  try {
    const auto pages = imageio::read_tiff(path);
    raw = pages.at(0);
  } catch (const std::exception&) {
    raw = imageio::read_image(path);
  }
  if (raw.channels() != 1) throw pipeline::PipelineError(path, "expected a grey image");
  cv::Mat f;
  const double scale = raw.depth() == CV_16U ? 1.0 / 65535.0 : raw.depth() == CV_8U ? 1.0 / 255.0 : 1.0;
  raw.convertTo(f, CV_32FC1, scale);
  return f;
}

pipeline::coded::CodedInput input_from(const std::string& image, const std::string& aperture, bool lcos) {
  pipeline::coded::CodedInput in;
  in.image = load_grey(image);
  optics::AperturePattern p;
  try {
    p = optics::named_aperture(aperture);
  } catch (const optics::ApertureError& e) {
    throw pipeline::PipelineError("--apertures", e.what());
  }
  pipeline::coded::LightModel light;
  if (lcos) light = pipeline::coded::lcos_light_model();
  in.transmittance = pipeline::coded::effective_transmittance(p.transmittance, light);
  in.pattern_id = p.id;
  return in;
}

// The pipeline's parameters: the preset and --set, then the options that set one.
nlohmann::json coded_params(const CodedArgs& a) {
  nlohmann::json params = with_preset(parse_set(a.sets), a.preset);
  if (!a.blur_range.empty()) params["blur_range"] = a.blur_range;
  if (!std::isnan(a.blur_px)) params["blur_px"] = a.blur_px;
  if (a.sigma > 0) params["sigma"] = a.sigma;
  return params;
}

// A session folder: the pipeline reads its frames and patterns from the folder.
nlohmann::json run_on_session(const CodedArgs& a, bool pair, const nlohmann::json& params, ProgressBar& bar) {
  pipeline::RunContext ctx;
  ctx.session_dir = a.inputs[0];
  ctx.out_dir = a.out;
  ctx.params = params;
  ctx.progress = [&bar](double f, const std::string& s) { bar.update(f, s); };
  ctx.cancel = &g_cancel;
  return pipeline::run_session(pair ? "coded_pair" : "coded_single", ctx);
}

// --rig into the context, with the focus distances --set gives for A and B.
void read_rig(const CodedArgs& a, const nlohmann::json& params, pipeline::coded::CodedRunContext& ctx) {
  std::ifstream in(a.rig);
  if (!in) throw pipeline::PipelineError("--rig", "cannot open " + a.rig);
  try {
    in >> ctx.rig;
  } catch (const std::exception& e) {
    throw pipeline::PipelineError("--rig", std::string("not valid JSON: ") + e.what());
  }
  if (params.contains("focus_distance_m")) ctx.focus_distance_m = params["focus_distance_m"].get<double>();
  // B focused elsewhere (two focal planes): its blur follows from A's through the rig's lens
  if (params.contains("focus_distance_b_m"))
    ctx.focus_distance_b_m = params["focus_distance_b_m"].get<double>();
}

// Image files with their apertures given on the command line.
nlohmann::json run_on_files(const CodedArgs& a, bool pair, const nlohmann::json& params, ProgressBar& bar) {
  const std::size_t need = pair ? 2 : 1;
  if (a.inputs.size() != need || a.apertures.size() != need)
    throw pipeline::PipelineError(
        "params.input",
        std::string("expected ") + (pair ? "two images and two apertures" : "one image and one aperture"));
  pipeline::coded::CodedRunContext ctx;
  ctx.params = params;
  if (!a.rig.empty()) read_rig(a, params, ctx);
  const nlohmann::json meta =
      ctx.rig.is_object() ? nlohmann::json{{"rig", ctx.rig}} : nlohmann::json::object();
  ctx.sigma = pipeline::coded::frame_sigma(params, meta, params.value("gain_db", 0.0), &ctx.sigma_source);
  ctx.light_model = {{"device", a.lcos ? "lcos" : "photomask"}};
  ctx.progress = [&bar](double f, const std::string& s) { bar.update(f, s); };
  ctx.cancel = &g_cancel;
  if (pair)
    return pipeline::coded::run_coded_pair(input_from(a.inputs[0], a.apertures[0], a.lcos),
                                           input_from(a.inputs[1], a.apertures[1], a.lcos), ctx, a.out);
  return pipeline::coded::run_coded_single(input_from(a.inputs[0], a.apertures[0], a.lcos), ctx, a.out);
}

// The one-line summary. The report is read with operator[] (a missing key reads as null, and the
// number it should be then fails as a json type error).
void print_summary(nlohmann::json& report, bool pair, const std::string& out) {
  if (pair) {
    std::cout << "coded pair: " << report["hypotheses_used"] << " blur hypotheses, mean confidence "
              << report["confidence_mean"].get<double>() << ", " << report["total_ms"].get<double>() / 1e3
              << " s → " << out << "\n";
  } else {
    std::cout << "coded single: blur " << report["blur_px"].get<double>() << " px ("
              << report["blur_source"].get<std::string>() << "), " << report["method"].get<std::string>()
              << ", " << report["total_ms"].get<double>() / 1e3 << " s → " << out << "\n";
  }
}

void run(const CodedArgs& a, bool pair, const GlobalOptions& opts, int& exit_code) {
  const char* cmd = pair ? "process coded-pair" : "process coded-single";
  ProgressBar bar(!opts.quiet);
  g_cancel.store(false);
  auto previous = std::signal(SIGINT, coded_on_interrupt);
  try {
    const nlohmann::json params = coded_params(a);
    const bool session = a.inputs.size() == 1 && std::filesystem::is_directory(a.inputs[0]);
    nlohmann::json report =
        session ? run_on_session(a, pair, params, bar) : run_on_files(a, pair, params, bar);
    bar.finish();
    if (opts.json) {
      std::cout << report.dump() << "\n";
    } else {
      print_summary(report, pair, a.out);
    }
    warn_regime(report, "psfcam process coded");
    exit_code = kExitOk;
  } catch (const pipeline::PipelineError& e) {
    bar.finish();
    if (opts.json) std::cout << nlohmann::json{{"error", e.what()}, {"field", e.field()}}.dump() << "\n";
    std::cerr << "psfcam " << cmd << ": " << e.field() << ": " << e.what() << "\n";
    exit_code =
        e.field().rfind("params", 0) == 0 || e.field().rfind("--", 0) == 0 ? kExitUsage : kExitFailure;
  } catch (const std::invalid_argument& e) {
    bar.finish();
    std::cerr << "psfcam " << cmd << ": " << e.what() << "\n";
    exit_code = kExitUsage;
  } catch (const std::exception& e) {
    bar.finish();
    std::cerr << "psfcam " << cmd << ": " << e.what() << "\n";
    exit_code = kExitFailure;
  }
  std::signal(SIGINT, previous);
}

void add_common(CLI::App* sub, CodedArgs& a) {
  sub->add_option("--out,-o", a.out, "output folder (created)")->required();
  sub->add_option("--sigma", a.sigma,
                  "noise std of the (first) image, 0..1 range; default: from the rig's gain table");
  sub->add_option("--rig", a.rig, "rig profile JSON (lens → depth.tif, noise table)");
  sub->add_flag("--lcos", a.lcos, "the patterns were shown on the LCoS (fill factor 0.92, contrast 221:1)");
  sub->add_option("--set", a.sets, "parameter k=v (see pipeline/README_coded.md; repeatable)");
  add_preset_option(sub, a.preset);
}

const CommandRegistrar kPair("process coded-pair", [](CLI::App& parent, const GlobalOptions& opts,
                                                      int& exit_code) {
  auto a = std::make_shared<CodedArgs>();
  CLI::App* sub = parent.add_subcommand(
      "coded-pair", "coded aperture pair DFD: blur/depth, all-in-focus, confidence (docs/methods.md §3)");
  sub->add_option("--input,-i", a->inputs, "images A and B (or one session folder)")
      ->required()
      ->expected(1, 2);
  sub->add_option("--apertures", a->apertures, "patterns of A and B (names or .png/.json)")->expected(0, 2);
  sub->add_option("--blur-range", a->blur_range, "scene blur range MIN:MAX in px (signed)");
  add_common(sub, *a);
  sub->callback([a, &opts, &exit_code] { run(*a, true, opts, exit_code); });
});

const CommandRegistrar kSingle("process coded-single", [](CLI::App& parent, const GlobalOptions& opts,
                                                          int& exit_code) {
  auto a = std::make_shared<CodedArgs>();
  CLI::App* sub =
      parent.add_subcommand("coded-single", "coded aperture deblurring (Wiener with the 1/f prior, eq 3.12)");
  sub->add_option("--input,-i", a->inputs, "image (or one session folder)")->required()->expected(1);
  sub->add_option("--aperture", a->apertures, "pattern (name or .png/.json)")->expected(0, 1);
  sub->add_option("--blur-px", a->blur_px, "known blur size (px, signed)");
  sub->add_option("--blur-range", a->blur_range, "search the blur over MIN:MAX px");
  add_common(sub, *a);
  sub->callback([a, &opts, &exit_code] { run(*a, false, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
