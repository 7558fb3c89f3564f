#pragma once
// Presets: named parameter sets of a mode — `fast`, `balanced` (the defaults) and `best` — each a
// point on the mode's measured speed–accuracy frontier (docs/results/frontier/). A caller picks
// one by the `preset` key of the mode's parameters (`psfcam process --preset`, `preset` in
// capture.start and pipeline.run, the rig profile's pipeline.preset); a key the caller also sets
// wins over the preset's value.

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace psfcam::pipeline {

struct Preset {
  std::string name;
  std::string summary;                               // one line: what it trades, and what it measured
  nlohmann::json params = nlohmann::json::object();  // the keys it sets ({} for balanced)
};

inline constexpr const char* kDefaultPreset = "balanced";

// The preset names, in order of speed: fast, balanced, best. A mode has balanced and those of the
// others its frontier was measured for (coded_single: balanced only, the suite has no
// single-frame scenes yet).
const std::vector<std::string>& preset_names();

// A mode's presets ("sweep", "coded_pair", "coded_single", "diffusion_pair"), fastest first; a
// PipelineError("mode") for another mode.
const std::vector<Preset>& mode_presets(const std::string& mode);

// `params` with the preset its "preset" key names (balanced when absent) laid under the caller's
// own keys; the result keeps "preset" with the name. A PipelineError("params.preset") for a name
// that is not a preset, listing the known ones. `params` null is an empty object.
nlohmann::json apply_preset(const std::string& mode, const nlohmann::json& params);

}  // namespace psfcam::pipeline
