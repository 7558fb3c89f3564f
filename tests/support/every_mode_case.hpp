#pragma once
// The pipeline modes, each with a small simulated scene and rig it runs on and the params it needs
// (a blur range where the mode requires one): the list the parameterised tests that must hold for
// every mode (cancel rule, presets) run over.
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>
#include <ostream>
#include <string>
#include <vector>

namespace psfcam::testing {

struct ModeCase {
  std::string mode, scene, rig;
  nlohmann::json params;
};

inline void PrintTo(const ModeCase& c, std::ostream* os) { *os << c.mode; }

inline std::vector<ModeCase> every_mode_case() {
  return {{"sweep", "plane", "sim-voicecoil", nlohmann::json::object()},
          {"coded_pair", "plane", "sim-lcos", {{"blur_range", "0:6"}}},
          {"coded_single", "plane", "sim-lcos", {{"blur_range", "0:6"}}},
          {"diffusion_pair", "cards", "sim-lcos", nlohmann::json::object()}};
}

// The test name of a case: its mode.
inline std::string mode_case_name(const ::testing::TestParamInfo<ModeCase>& info) { return info.param.mode; }

}  // namespace psfcam::testing
