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
  std::string name;         // "exposure", "motor_start", "strobe", ...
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
};

}  // namespace psfcam::drivers
