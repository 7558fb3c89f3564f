#pragma once
// GPIO trigger lines (libgpiod 1.6): output pulses for exposure / motor start, input lines with
// kernel edge timestamps (the camera's exposure-active strobe).
//
// Rig profile entry:
//   "trigger": {"backend": "gpiod", "chip": "gpiochip0", "consumer": "psfcamd",
//               "lines": [{"name": "exposure", "offset": 17, "output": true},
//                         {"name": "motor_start", "offset": 22, "output": true, "active_low": true},
//                         {"name": "strobe", "offset": 27, "output": false}]}
// Kernel edge timestamps are CLOCK_MONOTONIC on Linux ≥ 5.7 (CLOCK_REALTIME before); set
// "edge_clock": "realtime" on older kernels and they are converted.

#include <chrono>
#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "psfcam/drivers/trigger_io.hpp"

namespace psfcam::drivers::gpiod {

struct GpioEdge {
  bool rising = true;
  std::int64_t timestamp_ns = 0;  // as the kernel stamped it
};

// The seam over the few libgpiod calls the driver makes (tests substitute a fake chip).
// Errors are std::system_error carrying errno.
class GpioChip {
 public:
  virtual ~GpioChip() = default;
  virtual void open(const std::string& chip) = 0;
  virtual void close() = 0;
  virtual std::string label() const = 0;
  virtual void request_output(unsigned offset, const std::string& consumer, bool active_low) = 0;
  virtual void request_edges(unsigned offset, const std::string& consumer, bool active_low) = 0;
  // `active` is the logical level (active_low already applied by the kernel).
  virtual void set_value(unsigned offset, bool active) = 0;
  virtual std::optional<GpioEdge> wait_edge(unsigned offset, std::chrono::nanoseconds timeout) = 0;
};

std::unique_ptr<GpioChip> make_libgpiod_chip();

// measure_trigger_latency() (psfcam/drivers/trigger_io.hpp) works on any TriggerIo, this one included.

std::unique_ptr<TriggerIo> make_gpiod_trigger(const std::string& name, const nlohmann::json& cfg);
std::unique_ptr<TriggerIo> make_gpiod_trigger(const std::string& name, const nlohmann::json& cfg,
                                              std::unique_ptr<GpioChip> chip);

}  // namespace psfcam::drivers::gpiod
