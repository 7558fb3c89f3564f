// Fuzzes the config loader: daemon config text with an inline rig profile, and rig profiles.
// Every input either loads or yields a ConfigError naming a field.
#include <cstddef>
#include <cstdint>
#include <string>

#include "psfcam/config/config.hpp"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  try {
    (void)psfcam::config::parse_daemon_config(text, "fuzz.json");
  } catch (const psfcam::config::ConfigError&) {
  }
  const nlohmann::json j = nlohmann::json::parse(text, nullptr, false);
  if (!j.is_discarded()) {
    try {
      (void)psfcam::config::validate_rig(j, "fuzz-rig.json");
    } catch (const psfcam::config::ConfigError&) {
    }
  }
  return 0;
}
