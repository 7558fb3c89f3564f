// `psfcam process sweep --input STACK --out DIR [--set k=v ...]`: the focal-sweep pipeline on a
// stack stored on disk (session folder, multi-page TIFF or folder of images; pipeline/README.md).
#include <atomic>
#include <csignal>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>

#include "cli_util.hpp"
#include "commands.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

namespace psfcam::tools {
namespace {

struct ProcessSweepArgs {
  std::string input;
  std::string out;
  std::vector<std::string> sets;
  std::string preset;
};

std::atomic<bool> g_cancel{false};
extern "C" void sweep_on_interrupt(int) { g_cancel.store(true); }

void run(const ProcessSweepArgs& a, const GlobalOptions& opts, int& exit_code) {
  pipeline::RunContext ctx;
  try {
    ctx.params = with_preset(parse_set(a.sets), a.preset);
  } catch (const std::invalid_argument& e) {
    std::cerr << "psfcam process sweep: " << e.what() << "\n";
    exit_code = kExitUsage;
    return;
  }
  ctx.session_dir = a.input;
  ctx.out_dir = a.out;
  ctx.release_freed_before_writing = true;  // one run, then the process ends: the lower peak
  ProgressBar bar(!opts.quiet);
  ctx.progress = [&bar](double f, const std::string& stage) { bar.update(f, stage); };
  // Ctrl-C asks the run to stop between stages instead of killing it mid-write.
  g_cancel.store(false);
  ctx.cancel = &g_cancel;
  auto previous = std::signal(SIGINT, sweep_on_interrupt);
  try {
    const nlohmann::json report = pipeline::run_session("sweep", ctx);
    bar.finish();
    if (opts.json) {
      std::cout << report.dump() << "\n";
    } else {
      std::cout << "sweep: " << report["frames"] << " frames " << report["size"][0] << "x"
                << report["size"][1] << ", method " << report["method"].get<std::string>() << ", "
                << report["total_ms"].get<double>() / 1000.0 << " s → " << a.out << "\n";
      for (const auto& s : report["stages"]) {
        std::cout << "  " << s["name"].get<std::string>() << ": " << s["ms"].get<double>() << " ms";
        if (s["model"].contains("motion_model"))
          std::cout << " (motion model " << s["model"]["motion_model"].get<std::string>() << ")";
        if (s["model"].contains("levels_used")) std::cout << " (" << s["model"]["levels_used"] << " levels)";
        std::cout << "\n";
      }
      if (!report["depth"]["available"].get<bool>())
        std::cout << "  no depth.tif: " << report["depth"].value("reason", std::string()) << "\n";
    }
    warn_regime(report, "psfcam process sweep");
    exit_code = kExitOk;
  } catch (const pipeline::PipelineError& e) {
    bar.finish();
    if (opts.json) std::cout << nlohmann::json{{"error", e.what()}, {"field", e.field()}}.dump() << "\n";
    std::cerr << "psfcam process sweep: " << e.what() << "\n";
    exit_code = e.field().rfind("params", 0) == 0 ? kExitUsage : kExitFailure;
  } catch (const std::exception& e) {
    bar.finish();
    std::cerr << "psfcam process sweep: " << e.what() << "\n";
    exit_code = kExitFailure;
  }
  std::signal(SIGINT, previous);
}

const CommandRegistrar kProcessSweep("process sweep", [](CLI::App& parent, const GlobalOptions& opts,
                                                         int& exit_code) {
  auto args = std::make_shared<ProcessSweepArgs>();
  CLI::App* sub = parent.add_subcommand(
      "sweep", "focal sweep: all-in-focus image, in-focus index map, depth, confidence (docs/methods.md §5)");
  sub->add_option("--input,-i", args->input, "session folder, multi-page TIFF, or folder of images")
      ->required();
  sub->add_option("--out,-o", args->out, "output folder (created)")->required();
  sub->add_option(
      "--set", args->sets,
      "parameter k=v (repeatable; `psfcam params sweep` lists each with its default and range): " +
          pipeline::sweep::sweep_param_table().keys());
  add_preset_option(sub, args->preset);
  sub->callback([args, &opts, &exit_code] { run(*args, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
