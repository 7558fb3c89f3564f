#pragma once
// The rig profile's "sync" section: which device leads the exposures of a sweep and how the lines
// are wired (docs/hardware.md, "Synchronisation").

#include <nlohmann/json.hpp>
#include <optional>
#include <string>

#include "psfcam/daemon/errors.hpp"

namespace psfcam::daemon::sync {

enum class Strategy { controller_master, camera_master, host_trigger, free_run };
const char* to_string(Strategy s);
std::optional<Strategy> strategy_from_string(const std::string& s);

struct SyncConfig {
  Strategy strategy = Strategy::free_run;
  std::string trigger_line = "exposure";  // trigger io output wired to the camera's trigger input
  std::string strobe_line = "strobe";     // trigger io input wired to the camera's exposure-active output
  std::string camera_trigger_source = "Line0";  // the camera's trigger input (external trigger)
  std::string host_trigger_via =
      "software";                 // host_trigger: "software" (camera command) or "line" (GPIO pulse)
  double trigger_latency_us = 0;  // trigger edge (or software command) to exposure start
  double strobe_latency_us = 0;   // exposure start to the strobe edge's timestamp
  double pulse_width_us = 100;
  double pattern_settle_ms = 0;   // extra time after the modulator reports a pattern stable
  double tolerance_steps = 0.25;  // a slot's mid-exposure position may be this far off plan
  int realtime_priority = 50;     // SCHED_FIFO priority of the trigger thread, where permitted; 0: off

  // From rig["sync"] (absent: free_run); `override_strategy` from capture.start params.sync.
  // CaptureError(invalid_params) naming rig.sync.<key> or params.params.sync.
  static SyncConfig from_rig(const nlohmann::json& rig, const std::optional<std::string>& override_strategy);
  nlohmann::json to_json() const;
};

}  // namespace psfcam::daemon::sync
