#include "psfcam/daemon/sync/sync_config.hpp"

namespace psfcam::daemon::sync {
using nlohmann::json;
using Kind = CaptureError::Kind;

const char* to_string(Strategy s) {
  switch (s) {
    case Strategy::controller_master:
      return "controller_master";
    case Strategy::camera_master:
      return "camera_master";
    case Strategy::host_trigger:
      return "host_trigger";
    case Strategy::free_run:
      return "free_run";
  }
  return "free_run";
}

std::optional<Strategy> strategy_from_string(const std::string& s) {
  for (Strategy x :
       {Strategy::controller_master, Strategy::camera_master, Strategy::host_trigger, Strategy::free_run})
    if (s == to_string(x)) return x;
  return std::nullopt;
}

namespace {

[[noreturn]] void bad(const std::string& field, const std::string& message) {
  throw CaptureError(Kind::invalid_params, field, field + ": " + message);
}

double number(const json& j, const char* key, double fallback, double lo, double hi) {
  if (!j.contains(key)) return fallback;
  const std::string field = std::string("rig.sync.") + key;
  if (!j[key].is_number()) bad(field, "expected a number");
  const double x = j[key].get<double>();
  if (!(x >= lo && x <= hi))
    bad(field, std::to_string(x) + " is outside [" + std::to_string(lo) + ", " + std::to_string(hi) + "]");
  return x;
}

std::string text(const json& j, const char* key, const std::string& fallback) {
  if (!j.contains(key)) return fallback;
  if (!j[key].is_string() || j[key].get<std::string>().empty())
    bad(std::string("rig.sync.") + key, "expected a non-empty string");
  return j[key].get<std::string>();
}

}  // namespace

SyncConfig SyncConfig::from_rig(const json& rig, const std::optional<std::string>& override_strategy) {
  SyncConfig c;
  const json j = rig.value("sync", json::object());
  if (!j.is_object()) bad("rig.sync", "expected an object");
  const std::string name = override_strategy ? *override_strategy : text(j, "strategy", "free_run");
  const auto s = strategy_from_string(name);
  if (!s)
    bad(override_strategy ? "params.params.sync" : "rig.sync.strategy",
        "'" + name + "' is not one of controller_master, camera_master, host_trigger, free_run");
  c.strategy = *s;
  c.trigger_line = text(j, "trigger_line", c.trigger_line);
  c.strobe_line = text(j, "strobe_line", c.strobe_line);
  c.camera_trigger_source = text(j, "camera_trigger_source", c.camera_trigger_source);
  c.host_trigger_via = text(j, "host_trigger_via", c.host_trigger_via);
  if (c.host_trigger_via != "software" && c.host_trigger_via != "line")
    bad("rig.sync.host_trigger_via", "expected software or line");
  c.trigger_latency_us = number(j, "trigger_latency_us", c.trigger_latency_us, 0, 1e6);
  c.strobe_latency_us = number(j, "strobe_latency_us", c.strobe_latency_us, 0, 1e6);
  c.pulse_width_us = number(j, "pulse_width_us", c.pulse_width_us, 1, 1e6);
  c.pattern_settle_ms = number(j, "pattern_settle_ms", c.pattern_settle_ms, 0, 1e4);
  c.tolerance_steps = number(j, "tolerance_steps", c.tolerance_steps, 0.01, 10);
  c.realtime_priority = static_cast<int>(number(j, "realtime_priority", c.realtime_priority, 0, 99));
  return c;
}

json SyncConfig::to_json() const {
  return {{"strategy", to_string(strategy)},
          {"trigger_line", trigger_line},
          {"strobe_line", strobe_line},
          {"camera_trigger_source", camera_trigger_source},
          {"host_trigger_via", host_trigger_via},
          {"trigger_latency_us", trigger_latency_us},
          {"strobe_latency_us", strobe_latency_us},
          {"pulse_width_us", pulse_width_us},
          {"pattern_settle_ms", pattern_settle_ms},
          {"tolerance_steps", tolerance_steps},
          {"realtime_priority", realtime_priority}};
}

}  // namespace psfcam::daemon::sync
