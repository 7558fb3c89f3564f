#pragma once
// Shared helpers for the simulator's unit tests.

#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

namespace psfcam::sim::testing {

inline nlohmann::json rig(const std::string& name) {
  std::ifstream in(std::string(PSFCAM_SOURCE_DIR) + "/config/rigs/" + name + ".json");
  return nlohmann::json::parse(in);
}

}  // namespace psfcam::sim::testing
