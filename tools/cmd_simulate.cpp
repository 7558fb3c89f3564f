// `psfcam simulate SCENE --mode MODE --out DIR [--rig RIG] [--set k=v ...]`: render a simulated
// capture session (frames, meta.json, truth/) with the rig simulator (sim/README.md).
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>

#include "commands.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/sim/scene.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::tools {
namespace {

struct SimulateArgs {
  std::string scene;
  std::string mode = "sweep";
  std::string out;
  std::string rig;
  std::vector<std::string> sets;
};

// "k=v": v is JSON when it parses as JSON (numbers, arrays, true/false), otherwise a string.
nlohmann::json parse_sets(const std::vector<std::string>& sets) {
  nlohmann::json params = nlohmann::json::object();
  for (const auto& kv : sets) {
    const auto eq = kv.find('=');
    if (eq == std::string::npos || eq == 0)
      throw sim::SimError("--set", "expected key=value, got \"" + kv + "\"");
    const std::string key = kv.substr(0, eq), value = kv.substr(eq + 1);
    const auto parsed = nlohmann::json::parse(value, nullptr, false);
    params[key] = parsed.is_discarded() ? nlohmann::json(value) : parsed;
  }
  return params;
}

void progress_bar(int done, int total) {
  const int width = 30, filled = total > 0 ? done * width / total : width;
  std::cerr << "\rrendering [" << std::string(static_cast<std::size_t>(filled), '#')
            << std::string(static_cast<std::size_t>(width - filled), ' ') << "] " << done << "/" << total
            << " frames" << (done == total ? "\n" : "") << std::flush;
}

void run(const SimulateArgs& a, const GlobalOptions& opts, int& exit_code) {
  try {
    const nlohmann::json params = parse_sets(a.sets);
    const nlohmann::json rig = sim::load_rig(a.rig.empty() ? sim::default_rig_name(a.mode) : a.rig);
    sim::ProgressFn progress;
    if (!opts.quiet && !opts.json) progress = progress_bar;
    const nlohmann::json result = sim::simulate_session(a.scene, a.mode, rig, params, a.out, progress);
    if (opts.json) {
      std::cout << nlohmann::json{{"dir", result["dir"]},
                                  {"scene", a.scene},
                                  {"mode", a.mode},
                                  {"frames", result["meta"]["frames"].size()},
                                  {"truth", result["truth"]}}
                       .dump()
                << "\n";
    } else {
      const auto& t = result["truth"];
      std::cout << "wrote " << result["meta"]["frames"].size() << " frames of scene " << a.scene << " ("
                << a.mode << ") to " << a.out << "\n"
                << "  rig " << rig.value("name", std::string("?")) << ", " << t["frame_size"][0] << "x"
                << t["frame_size"][1] << ", depth " << t["depth_range_mm_from_lens"][0].get<double>() / 1000.0
                << "–" << t["depth_range_mm_from_lens"][1].get<double>() / 1000.0 << " m, noise "
                << t["noise"]["model"].get<std::string>() << " (σ ≈ " << t["noise"]["sigma_at_half_scale"]
                << " at half scale)\n";
    }
    exit_code = kExitOk;
  } catch (const sim::SimError& e) {
    std::cerr << "psfcam simulate: " << e.what() << "\n";
    exit_code = kExitUsage;
  } catch (const std::exception& e) {
    std::cerr << "psfcam simulate: " << e.what() << "\n";
    exit_code = kExitFailure;
  }
}

const CommandRegistrar kSimulate("simulate", [](CLI::App& app, const GlobalOptions& opts, int& exit_code) {
  auto args = std::make_shared<SimulateArgs>();
  std::string scenes;
  for (const auto& n : sim::scene_names()) scenes += (scenes.empty() ? "" : ", ") + n;
  CLI::App* cmd =
      app.add_subcommand("simulate", "render a simulated capture session (frames, meta.json, truth/)");
  cmd->add_option("scene", args->scene, "built-in scene: " + scenes)->required();
  cmd->add_option("--mode", args->mode, "sweep | coded_pair | coded_single | diffusion_pair")
      ->check(CLI::IsMember(sim::mode_names()))
      ->capture_default_str();
  cmd->add_option("--out", args->out, "session folder to write")->required();
  cmd->add_option("--rig", args->rig,
                  "rig profile file or name (default: sim-voicecoil for sweep, else sim-lcos)");
  cmd->add_option("--set", args->sets, "scene/capture parameter key=value (repeatable; value may be JSON)")
      ->expected(1)
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeAll);
  cmd->callback([args, &opts, &exit_code] { run(*args, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
