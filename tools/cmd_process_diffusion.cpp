// `psfcam process diffusion-pair --input CLEAR.tif DIFFUSED.tif --diffuser gaussian:20deg
// --distance U_mm --rig RIG.json --out DIR`: depth from diffusion on two files (or one session
// folder) → diffusion.tif (px), depth.tif (mm behind the diffuser), confidence.tif, PNG previews,
// report.json (with the reflection model a, b).
#include <atomic>
#include <cmath>
#include <csignal>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>

#include "cli_util.hpp"
#include "commands.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::tools {
namespace {

std::atomic<bool> g_cancel{false};
extern "C" void diffusion_on_interrupt(int) { g_cancel.store(true); }

struct DiffusionArgs {
  std::vector<std::string> inputs;
  std::string diffuser;
  double distance_mm = 0.0;
  std::string depth_range;
  std::string rig;
  std::string out;
  std::vector<std::string> sets;
  std::string preset;
};

cv::Mat load_frame(const std::string& path, const char* field) {
  if (!std::filesystem::exists(path)) throw pipeline::PipelineError(field, "no such file: " + path);
  try {
    const std::string ext = std::filesystem::path(path).extension().string();
    if (ext == ".tif" || ext == ".tiff" || ext == ".TIF" || ext == ".TIFF")
      return imageio::read_tiff(path).at(0);
    return imageio::read_image(path);
  } catch (const std::exception& e) {
    throw pipeline::PipelineError(field, std::string("cannot read ") + path + ": " + e.what());
  }
}

int bit_depth_for(const cv::Mat& a, const cv::Mat& b, const nlohmann::json& rig) {
  const auto optics = rig.value("optics", nlohmann::json::object());
  if (optics.contains("bit_depth") && optics["bit_depth"].is_number_integer())
    return optics["bit_depth"].get<int>();
  if (a.depth() == CV_8U) return 8;
  double hi = 0.0;
  for (const cv::Mat* m : {&a, &b}) {
    double lo = 0.0;
    double mx = 0.0;
    cv::minMaxLoc(m->reshape(1), &lo, &mx);
    hi = std::max(hi, mx);
  }
  int bits = 8;
  while (bits < 16 && hi > std::pow(2.0, bits) - 1.0) ++bits;
  return bits;
}

nlohmann::json read_rig(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw pipeline::PipelineError("--rig", "cannot open " + path);
  try {
    return nlohmann::json::parse(in);
  } catch (const std::exception& e) {
    throw pipeline::PipelineError("--rig", path + " is not valid JSON: " + e.what());
  }
}

// The pipeline's parameters: the preset and --set, then --diffuser, --distance and --depth-range.
nlohmann::json diffusion_params(const DiffusionArgs& a) {
  nlohmann::json params = with_preset(parse_set(a.sets), a.preset);
  if (!a.diffuser.empty()) params["diffuser"] = a.diffuser;
  if (a.distance_mm != 0.0) {
    if (!(a.distance_mm > 0.0))
      throw pipeline::PipelineError("--distance", "expected a positive distance in mm");
    params["diffuser_distance_mm"] = a.distance_mm;
  }
  if (!a.depth_range.empty()) {
    const auto colon = a.depth_range.find(':');
    try {
      if (colon == std::string::npos) throw std::invalid_argument("no colon");
      params["depth_min_mm"] = std::stod(a.depth_range.substr(0, colon));
      params["depth_max_mm"] = std::stod(a.depth_range.substr(colon + 1));
    } catch (const std::exception&) {
      throw pipeline::PipelineError("--depth-range", "expected MIN:MAX in mm behind the diffuser, e.g. 0:3");
    }
  }
  return params;
}

// The rig profile of a run on files (--rig, for the lens and pixel pitch); the diffuser and its
// distance come from it or from the options.
nlohmann::json rig_for_files(const DiffusionArgs& a, const nlohmann::json& params) {
  if (a.rig.empty())
    throw pipeline::PipelineError("--rig", "a rig profile is needed for the lens and pixel pitch");
  nlohmann::json rig = read_rig(a.rig);
  if (!rig.contains("diffuser") && a.diffuser.empty()) {
    throw pipeline::PipelineError("--diffuser",
                                  "the rig has no diffuser section: give e.g. --diffuser gaussian:20deg");
  }
  if (!rig.contains("diffuser")) rig["diffuser"] = nlohmann::json::object();
  if (!rig["diffuser"].contains("distance_mm") && !params.contains("diffuser_distance_mm")) {
    throw pipeline::PipelineError("--distance",
                                  "the diffuser distance U (mm) is not in the rig: give --distance");
  }
  return rig;
}

// CLEAR and DIFFUSED image files: the pair run and its outputs written, the report returned.
nlohmann::json run_on_files(const DiffusionArgs& a, const nlohmann::json& params,
                            const pipeline::diffusion::ProgressFn& progress) {
  if (a.inputs.size() != 2) {
    throw pipeline::PipelineError("--input", "expected CLEAR and DIFFUSED images (or one session folder)");
  }
  const nlohmann::json rig = rig_for_files(a, params);
  const cv::Mat clear_raw = load_frame(a.inputs[0], "--input CLEAR");
  const cv::Mat diffused_raw = load_frame(a.inputs[1], "--input DIFFUSED");
  if (clear_raw.size() != diffused_raw.size() || clear_raw.channels() != diffused_raw.channels()) {
    throw pipeline::PipelineError("--input", "CLEAR and DIFFUSED differ in size or channels");
  }
  const int bits = bit_depth_for(clear_raw, diffused_raw, rig);
  const cv::Mat clear = pipeline::diffusion::to_unit_float(clear_raw, bits);
  const cv::Mat diffused = pipeline::diffusion::to_unit_float(diffused_raw, bits);
  const auto config = pipeline::diffusion::config_from_rig(rig, params, clear.size());
  auto result = pipeline::diffusion::run_diffusion_pair(clear, diffused, config, progress, &g_cancel);
  result.report["mode"] = "diffusion_pair";
  result.report["inputs"] = {{"clear", a.inputs[0]}, {"diffused", a.inputs[1]}, {"bit_depth", bits}};
  result.report["params"] = params;
  pipeline::diffusion::write_diffusion_outputs(a.out, result);
  return result.report;
}

// The summary lines. The report is read with operator[] (a missing key reads as null, and the number
// it should be then fails as a json type error).
void print_summary(nlohmann::json& report, const std::string& out) {
  const auto& q = report["quality"];
  std::cout << "diffusion pair: " << report["search"]["sizes_px"]["count"] << " sizes "
            << report["search"]["sizes_px"]["first"].get<double>() << ".."
            << report["search"]["sizes_px"]["last"].get<double>()
            << " px; reflection a=" << report["reflection"]["a"].get<double>()
            << " b=" << report["reflection"]["b"].get<double>() << " ("
            << report["reflection"]["method"].get<std::string>() << ")\n";
  if (q["depth_mm"].contains("median")) {
    std::cout << "depth behind the diffuser: median " << q["depth_mm"]["median"].get<double>()
              << " mm (5–95 %: " << q["depth_mm"]["p05"].get<double>() << "–"
              << q["depth_mm"]["p95"].get<double>() << " mm), "
              << 100.0 * q["depth_mm"]["valid_fraction"].get<double>() << " % of pixels known\n";
  }
  std::cout << report["total_ms"].get<double>() / 1e3 << " s → " << out << "\n";
}

void run(const DiffusionArgs& a, const GlobalOptions& opts, int& exit_code) {
  ProgressBar bar(!opts.quiet);
  g_cancel.store(false);
  auto previous = std::signal(SIGINT, diffusion_on_interrupt);
  try {
    const nlohmann::json params = diffusion_params(a);
    const auto progress = [&bar](double f, const std::string& s) { bar.update(f, s); };
    nlohmann::json report;
    if (a.inputs.size() == 1 && std::filesystem::is_directory(a.inputs[0])) {
      pipeline::RunContext ctx;
      ctx.session_dir = a.inputs[0];
      ctx.out_dir = a.out;
      ctx.params = params;
      ctx.progress = progress;
      ctx.cancel = &g_cancel;
      report = pipeline::run_session("diffusion_pair", ctx);
    } else {
      report = run_on_files(a, params, progress);
    }
    bar.finish();
    if (opts.json) {
      std::cout << report.dump() << "\n";
    } else {
      print_summary(report, a.out);
    }
    warn_regime(report, "psfcam process diffusion-pair");
    exit_code = kExitOk;
  } catch (const pipeline::PipelineError& e) {
    bar.finish();
    if (opts.json) std::cout << nlohmann::json{{"error", e.what()}, {"field", e.field()}}.dump() << "\n";
    std::cerr << "psfcam process diffusion-pair: " << e.field() << ": " << e.what() << "\n";
    const bool usage = e.field().rfind("--", 0) == 0 || e.field().rfind("params", 0) == 0;
    exit_code = usage ? kExitUsage : kExitFailure;
  } catch (const std::invalid_argument& e) {
    bar.finish();
    std::cerr << "psfcam process diffusion-pair: " << e.what() << "\n";
    exit_code = kExitUsage;
  } catch (const std::exception& e) {
    bar.finish();
    std::cerr << "psfcam process diffusion-pair: " << e.what() << "\n";
    exit_code = kExitFailure;
  }
  std::signal(SIGINT, previous);
}

const CommandRegistrar kDiffusionPair("process diffusion-pair", [](CLI::App& parent,
                                                                   const GlobalOptions& opts,
                                                                   int& exit_code) {
  auto a = std::make_shared<DiffusionArgs>();
  CLI::App* sub = parent.add_subcommand(
      "diffusion-pair",
      "depth from diffusion: diffusion size, depth behind the diffuser, confidence (docs/methods.md §4)");
  sub->add_option("--input,-i", a->inputs, "CLEAR (no diffuser) and DIFFUSED images, or one session folder")
      ->required()
      ->expected(1, 2);
  sub->add_option("--diffuser", a->diffuser,
                  "diffuser: gaussian:20deg (θ = std), gaussian:fwhm=47deg, pillbox:5deg (θ = half-angle); "
                  "default: the rig's");
  sub->add_option("--distance", a->distance_mm, "diffuser distance U from the lens (mm); default: the rig's");
  sub->add_option("--depth-range", a->depth_range, "depths to search, MIN:MAX mm behind the diffuser");
  sub->add_option("--rig", a->rig, "rig profile JSON (optics, diffuser)");
  sub->add_option("--out,-o", a->out, "output folder (created)")->required();
  sub->add_option("--set", a->sets, "parameter k=v (see pipeline/README_diffusion.md; repeatable)");
  add_preset_option(sub, a->preset);
  sub->callback([a, &opts, &exit_code] { run(*a, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
