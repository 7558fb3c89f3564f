#pragma once
// Focus actuator: a voice coil moving the sensor or a linear stage moving the lens.
// Positions are in millimetres along the optical axis, in the actuator's own frame; the rig profile
// maps them to sensor (or lens) distance.

#include <chrono>
#include <cstdint>
#include <vector>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {

struct ActuatorLimits {
  double min_mm = 0.0;
  double max_mm = 1.0;
  double max_speed_mm_s = 10.0;
  double max_accel_mm_s2 = 500.0;
  double latency_ms = 1.0;         // command to motion start
  double position_noise_mm = 0.0;  // readback noise (1 sigma)
  double park_mm = 0.0;            // safe rest position
};

struct PositionSample {
  double position_mm = 0.0;
  std::int64_t host_monotonic_ns = 0;  // instant the position was valid
  bool moving = false;
};

class FocusActuator : public Device {
 public:
  using Device::Device;
  std::string kind() const override { return "focus_actuator"; }

  virtual ActuatorLimits limits() const = 0;
  // Start a trapezoidal move to `target_mm` with cruise speed `speed_mm_s` (≤ max) and the maximum
  // acceleration. Returns at once. Throws DeviceError(invalid_setting) outside travel or speed.
  virtual void move_to(double target_mm, double speed_mm_s) = 0;
  // Wait until the move has ended; throws DeviceError(timeout) after `timeout`.
  virtual void wait_idle(std::chrono::milliseconds timeout) = 0;
  // Readback (measured position and when it was valid).
  virtual PositionSample position() = 0;
  // The readings valid after `since_ns` (host monotonic), oldest first. An actuator whose
  // readings come with events of their own (a camera VCM's position in each frame's metadata)
  // keeps the recent ones, so a poller that ran late loses none; by default, position().
  virtual std::vector<PositionSample> readings_since(std::int64_t /*since_ns*/) { return {position()}; }
  // Whether each reading comes with a camera frame (the VCM's position in the frame's metadata),
  // so that reading it when a frame arrives costs no bus transaction; false for a stage on a bus.
  virtual bool readings_come_with_frames() const { return false; }
  virtual bool moving() = 0;
  // Stop now (decelerate at max).
  virtual void stop() = 0;
  // Move to limits().park_mm and wait; used at start-up, shutdown and after faults.
  virtual void park() = 0;
};

}  // namespace psfcam::drivers
