#pragma once
// Small helpers shared by the mock devices: settings validation against a JSON config.
#include <cmath>
#include <nlohmann/json.hpp>
#include <string>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers::mock {

inline double number_in(const std::string& device, const nlohmann::json& j, const std::string& key, double lo,
                        double hi) {
  const auto& v = j.at(key);
  if (!v.is_number()) throw DeviceError(ErrorKind::invalid_setting, device, key + ": expected a number", key);
  const double x = v.get<double>();
  if (!(x >= lo && x <= hi))
    throw DeviceError(ErrorKind::invalid_setting, device,
                      key + ": " + std::to_string(x) + " is outside [" + std::to_string(lo) + ", " +
                          std::to_string(hi) + "]",
                      key);
  return x;
}

// number_in for counts and indices: a fraction is refused, not truncated.
inline int integer_in(const std::string& device, const nlohmann::json& j, const std::string& key, int lo,
                      int hi) {
  const double x = number_in(device, j, key, lo, hi);
  if (std::floor(x) != x)
    throw DeviceError(ErrorKind::invalid_setting, device,
                      key + ": expected an integer, got " + std::to_string(x), key);
  return static_cast<int>(x);
}

// inject_fault on the focus actuator and the modulator: "disconnect" or "none" (reconnect).
inline bool fault_disconnects(const std::string& device, const nlohmann::json& settings) {
  const auto& v = settings.at("inject_fault");
  if (v != "disconnect" && v != "none")
    throw DeviceError(ErrorKind::invalid_setting, device, "inject_fault: expected disconnect or none",
                      "inject_fault");
  return v == "disconnect";
}

inline void reject_unknown(const std::string& device, const nlohmann::json& settings,
                           std::initializer_list<const char*> known) {
  if (!settings.is_object())
    throw DeviceError(ErrorKind::invalid_setting, device, "settings: expected an object", "settings");
  for (const auto& [k, v] : settings.items()) {
    bool ok = false;
    for (const char* name : known) ok = ok || k == name;
    if (!ok) {
      std::string list;
      for (const char* name : known) list += std::string(list.empty() ? "" : ", ") + name;
      throw DeviceError(ErrorKind::invalid_setting, device, k + ": unknown setting (known: " + list + ")", k);
    }
  }
}

inline void require_connected(const std::string& device, bool connected) {
  if (!connected) throw DeviceError(ErrorKind::not_connected, device, device + " is not connected");
}

}  // namespace psfcam::drivers::mock
