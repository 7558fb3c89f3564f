#include "psfcam/pipeline/presets.hpp"

#include <algorithm>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {

namespace {

// Each mode's presets. `balanced` is the defaults; `fast` and `best` are configurations that
// eval/frontier.py measured on the independent suite (docs/results/frontier/<mode>.md): `best`
// the most accurate point measured; `fast` the most accurate point at a third of the defaults'
// pipeline time or less (sweep), or, where no point is that quick without losing the defaults'
// accuracy, the quickest that keeps it (coded pair, diffusion pair: about 2x).
std::vector<Preset> sweep_presets() {
  return {
      {"fast",
       "the in-focus, index and fill stages on frames reduced 2x, one pyramid level, no coarse tier, no fill "
       "or "
       "edge refinement",
       {{"work_scale", 2}, {"k", 1}, {"coarse_d", 0}, {"fill_refine", 0}, {"edge_refine", 0}}},
      {"balanced", "the defaults", nlohmann::json::object()},
      {"best", "a 13 px aggregation window (r = 6): the defaults' ±1 share, a lower index error", {{"r", 6}}},
  };
}

std::vector<Preset> coded_pair_presets() {
  return {
      {"fast",
       "hypotheses 2 px apart (1 px refined), at most 12, a 15 px window, the pair taken as registered",
       {{"coarse_step_px", 2.0},
        {"fine_step_px", 1.0},
        {"max_hypotheses", 12},
        {"register", false},
        {"window_px", 15}}},
      {"balanced", "the defaults", nlohmann::json::object()},
      {"best",
       "hypotheses 0.5 px apart, at most 60, a 25 px window",
       {{"coarse_step_px", 0.5}, {"max_hypotheses", 60}, {"window_px", 25}}},
  };
}

// The independent suite has no single-frame scenes yet: only the defaults are measured.
std::vector<Preset> coded_single_presets() {
  return {{"balanced", "the defaults", nlohmann::json::object()}};
}

std::vector<Preset> diffusion_pair_presets() {
  return {
      // the search on the pair reduced 2×: on the independent suite as accurate as the defaults in
      // a third of their time, at half their spatial resolution (docs/results/frontier/README.md);
      // the full size range, since over 20 sizes the coarse pass does not repay itself
      {"fast",
       "the search at half size, 20 diffusion sizes, an 18 px window, the full size range",
       {{"work_scale", 2}, {"hypotheses", 20}, {"window_radius_px", 18}, {"size_range", "full"}}},
      {"balanced", "the defaults", nlohmann::json::object()},
      {"best", "45 diffusion sizes, an 18 px window", {{"hypotheses", 45}, {"window_radius_px", 18}}},
  };
}

}  // namespace

const std::vector<std::string>& preset_names() {
  static const std::vector<std::string> names = {"fast", "balanced", "best"};
  return names;
}

const std::vector<Preset>& mode_presets(const std::string& mode) {
  static const std::vector<Preset> sweep = sweep_presets();
  static const std::vector<Preset> coded_pair = coded_pair_presets();
  static const std::vector<Preset> coded_single = coded_single_presets();
  static const std::vector<Preset> diffusion_pair = diffusion_pair_presets();
  if (mode == "sweep") return sweep;
  if (mode == "coded_pair") return coded_pair;
  if (mode == "coded_single") return coded_single;
  if (mode == "diffusion_pair") return diffusion_pair;
  throw PipelineError("mode", "no presets for mode '" + mode + "'");
}

nlohmann::json apply_preset(const std::string& mode, const nlohmann::json& params) {
  if (!params.is_null() && !params.is_object())
    throw PipelineError("params", mode + " parameters must be a JSON object");
  std::string name = kDefaultPreset;
  if (params.is_object() && params.contains("preset")) {
    const auto& v = params["preset"];
    if (!v.is_string())
      throw PipelineError("params.preset", "params.preset must be a string, got " + v.dump());
    name = v.get<std::string>();
  }
  const std::vector<Preset>& presets = mode_presets(mode);
  const auto it =
      std::find_if(presets.begin(), presets.end(), [&](const Preset& p) { return p.name == name; });
  if (it == presets.end()) {
    std::string known;
    for (const auto& p : presets) known += (known.empty() ? "" : ", ") + p.name;
    // The name is echoed at most 64 characters long: it comes from the client.
    const std::string shown = name.size() > 64 ? name.substr(0, 64) + "…" : name;
    throw PipelineError("params.preset",
                        "params.preset: unknown " + mode + " preset '" + shown + "' (known: " + known + ")");
  }
  nlohmann::json out = it->params;
  if (params.is_object())
    for (const auto& [k, v] : params.items()) out[k] = v;
  out["preset"] = name;
  return out;
}

}  // namespace psfcam::pipeline
