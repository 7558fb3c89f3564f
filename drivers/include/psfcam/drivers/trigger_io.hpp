#pragma once
// Trigger lines: outputs for exposure/motor-start pulses, inputs with timestamped edges (strobe).

#include <chrono>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {

struct TriggerLine {
  std::string name;  // "exposure", "motor_start", "strobe", ...
  bool output = true;
  bool active_low = false;
};

struct Edge {
  std::string line;
  bool rising = true;
  std::int64_t timestamp_ns = 0;  // kernel/host CLOCK_MONOTONIC of the edge
};

class TriggerIo : public Device {
 public:
  using Device::Device;
  std::string kind() const override { return "trigger_io"; }

  virtual std::vector<TriggerLine> lines() const = 0;
  // Drive an output line active for `width`; returns the CLOCK_MONOTONIC instant of the leading edge.
  virtual std::int64_t pulse(const std::string& line, std::chrono::microseconds width) = 0;
  virtual void set_level(const std::string& line, bool active) = 0;
  // Next edge on an input line, or nullopt after `timeout`.
  virtual std::optional<Edge> wait_edge(const std::string& line, std::chrono::milliseconds timeout) = 0;

  // Position-timed pulses (sync strategy controller_master): a controller that reads the focus
  // actuator's encoder emits one pulse of `width` on `line` as the actuator crosses each of
  // `positions_mm` in turn during its next move, without the host in the loop. Controllers that
  // cannot say false and throw DeviceError(unsupported).
  virtual bool can_pulse_at_positions() const { return false; }
  virtual void arm_position_pulses(const std::string& line, const std::vector<double>& positions_mm,
                                   std::chrono::microseconds width);
  // Leading-edge instants (host CLOCK_MONOTONIC) of the pulses emitted since arming, in order.
  virtual std::vector<std::int64_t> emitted_pulses() const { return {}; }
  virtual void disarm_pulses() {}
};

// Trigger-to-edge latency over `count` pulses on `output`, observed as rising edges on `input`
// (exposure trigger → camera strobe); the sequencer measures it before a capture and reports it.
struct LatencyStats {
  int pulses = 0, observed = 0;  // observed < pulses: edges missed within the period
  double mean_us = 0, std_us = 0, min_us = 0, max_us = 0;
  nlohmann::json to_json() const;
};
LatencyStats measure_trigger_latency(TriggerIo& io, const std::string& output, const std::string& input,
                                     int count, std::chrono::microseconds width,
                                     std::chrono::milliseconds period);

}  // namespace psfcam::drivers
