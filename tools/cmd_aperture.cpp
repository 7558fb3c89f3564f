// `psfcam aperture evaluate PATTERN... --sigma S` and `psfcam aperture optimize [--pair] --sigma S
// --out FILE`: aperture quality (eq 3.15, eq 4.8–4.9) and genetic search (Table 3.1), offline.
#include <atomic>
#include <csignal>
#include <iomanip>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>

#include "cli_util.hpp"
#include "commands.hpp"
#include "psfcam/pipeline/coded/aperture_jobs.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::tools {
namespace {

std::atomic<bool> g_cancel{false};
extern "C" void aperture_on_interrupt(int) { g_cancel.store(true); }

struct EvaluateArgs {
  std::vector<std::string> patterns;
  double sigma = 0.005;
  double blur_px = 26;
  int grid = 64;
  std::string noise_model = "same_sigma";
  bool lcos = false;
  bool pair = false;
  double pair_blur_px = 15;
  bool slices = false;
};

struct OptimizeArgs {
  double sigma = 0.005;
  bool pair = false;
  std::string out;
  std::uint64_t seed = 1;
  int threads = 2;
  std::vector<std::string> sets;
};

int report_error(const char* cmd, const std::exception& e, const GlobalOptions& opts) {
  if (const auto* pe = dynamic_cast<const pipeline::PipelineError*>(&e)) {
    if (opts.json) std::cout << nlohmann::json{{"error", pe->what()}, {"field", pe->field()}}.dump() << "\n";
    std::cerr << "psfcam " << cmd << ": " << pe->field() << ": " << pe->what() << "\n";
    return pe->field().rfind("params", 0) == 0 ? kExitUsage : kExitFailure;
  }
  std::cerr << "psfcam " << cmd << ": " << e.what() << "\n";
  return kExitFailure;
}

void evaluate(const EvaluateArgs& a, const GlobalOptions& opts, int& exit_code) {
  nlohmann::json params = {{"patterns", a.patterns},
                           {"sigma", a.sigma},
                           {"blur_px", a.blur_px},
                           {"grid", a.grid},
                           {"noise_model", a.noise_model},
                           {"lcos", a.lcos},
                           {"pair", a.pair},
                           {"pair_blur_px", a.pair_blur_px},
                           {"slices", a.slices}};
  try {
    const nlohmann::json r = pipeline::evaluate_apertures(params);
    if (opts.json) {
      std::cout << r.dump() << "\n";
    } else {
      std::cout << "R (eq 3.15, mean over frequencies) at blur " << a.blur_px << " px, sigma " << a.sigma
                << ", noise model " << a.noise_model << (a.lcos ? ", LCoS" : "") << "\n";
      std::cout << std::left << std::setw(22) << "pattern" << std::setw(8) << "size" << std::setw(14) << "R"
                << std::setw(12) << "rmse"
                << "open\n";
      for (const auto& x : r["results"])
        std::cout << std::setw(22) << x["id"].get<std::string>() << std::setw(8) << x["size"].get<int>()
                  << std::setw(14) << x["R"].get<double>() << std::setw(12) << x["rmse"].get<double>()
                  << x["open_fraction"].get<double>() << "\n";
      if (r.contains("pair"))
        std::cout << "pair R (eq 4.9, larger is better) at d* = " << a.pair_blur_px
                  << " px: " << r["pair"]["R"].get<double>() << "\n";
    }
    exit_code = kExitOk;
  } catch (const std::exception& e) {
    exit_code = report_error("aperture evaluate", e, opts);
  }
}

void optimize(const OptimizeArgs& a, const GlobalOptions& opts, int& exit_code) {
  nlohmann::json params;
  try {
    params = parse_set(a.sets);
  } catch (const std::invalid_argument& e) {
    std::cerr << "psfcam aperture optimize: " << e.what() << "\n";
    exit_code = kExitUsage;
    return;
  }
  params["sigma"] = a.sigma;
  params["pair"] = a.pair;
  params["seed"] = a.seed;
  params["threads"] = a.threads;
  if (!a.out.empty()) params["out"] = a.out;
  ProgressBar bar(!opts.quiet);
  g_cancel.store(false);
  auto previous = std::signal(SIGINT, aperture_on_interrupt);
  try {
    const nlohmann::json r = pipeline::optimize_aperture(
        params,
        [&bar](double f, const nlohmann::json& p) {
          std::ostringstream label;
          label << "gen " << p["generation"].get<int>() << ", best " << p["best"].get<double>();
          bar.update(f, label.str());
        },
        &g_cancel);
    bar.finish();
    if (opts.json) {
      std::cout << r.dump() << "\n";
    } else {
      std::cout << (a.pair ? "pair" : "single") << " aperture for sigma " << a.sigma
                << ": R = " << r["R"].get<double>() << " after " << r["evaluations"].get<long>()
                << " evaluations in " << r["seconds"].get<double>() << " s";
      if (r.contains("R_circular")) std::cout << " (circular: " << r["R_circular"].get<double>() << ")";
      if (r.contains("R_circular_pair_1_5"))
        std::cout << " (circular pair 1.5: " << r["R_circular_pair_1_5"].get<double>() << ")";
      std::cout << "\n";
      if (r.contains("files"))
        for (const auto& f : r["files"]) std::cout << "  wrote " << f.get<std::string>() << "\n";
    }
    exit_code = r.value("cancelled", false) ? kExitFailure : kExitOk;
  } catch (const std::exception& e) {
    bar.finish();
    exit_code = report_error("aperture optimize", e, opts);
  }
  std::signal(SIGINT, previous);
}

const CommandRegistrar kEvaluate("aperture evaluate", [](CLI::App& parent, const GlobalOptions& opts,
                                                         int& exit_code) {
  auto a = std::make_shared<EvaluateArgs>();
  CLI::App* sub = parent.add_subcommand(
      "evaluate", "aperture quality R(K, sigma), eq 3.15 (and the pair criterion, eq 4.9)");
  sub->add_option("patterns", a->patterns,
                  "circular, circular:R, gaussian, gaussian:W, open, levin2007, veeraraghavan2007, or "
                  ".png/.json files")
      ->required();
  sub->add_option("--sigma", a->sigma, "noise std, image range 0..1")->capture_default_str();
  sub->add_option("--blur-px", a->blur_px, "evaluation blur size (px)")->capture_default_str();
  sub->add_option("--grid", a->grid, "frequency grid size")->capture_default_str();
  sub->add_option("--noise-model", a->noise_model, "same_sigma | shot | read")->capture_default_str();
  sub->add_flag("--lcos", a->lcos, "model the LCoS (fill factor 0.92, contrast 221:1)");
  sub->add_flag("--pair", a->pair, "also score the two patterns as a DFD pair (eq 4.9)");
  sub->add_option("--pair-blur-px", a->pair_blur_px, "d* of the pair criterion")->capture_default_str();
  sub->add_flag("--slices", a->slices, "include power-spectrum slices in --json output");
  sub->callback([a, &opts, &exit_code] { evaluate(*a, opts, exit_code); });
});

const CommandRegistrar kOptimize("aperture optimize", [](CLI::App& parent, const GlobalOptions& opts,
                                                         int& exit_code) {
  auto a = std::make_shared<OptimizeArgs>();
  CLI::App* sub =
      parent.add_subcommand("optimize", "genetic aperture search (Table 3.1); --pair: coded pair for DFD");
  sub->add_option("--sigma", a->sigma, "noise std the aperture is optimised for")->required();
  sub->add_flag("--pair", a->pair, "optimise an aperture pair (11x11 GA, then gradient refinement to 33x33)");
  sub->add_option("--out,-o", a->out, "output file (writes FILE.json and FILE.png; pairs FILE-A/-B)");
  sub->add_option("--seed", a->seed, "random seed (results are deterministic for a seed)")
      ->capture_default_str();
  sub->add_option("--threads", a->threads, "evaluation threads")->capture_default_str();
  sub->add_option(
      "--set", a->sets,
      "k=v: population, keep, crossover, mutation, generations, grid_n, blur_px, grid, noise_model, "
      "lcos, refine_grids, refine_iterations, pair_blur_px, search (genetic | random_linear | random: "
      "baselines at the same budget), patience (repeatable)");
  sub->callback([a, &opts, &exit_code] { optimize(*a, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
