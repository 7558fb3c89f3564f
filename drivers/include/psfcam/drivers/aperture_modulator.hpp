#pragma once
// Programmable aperture (reflective LCoS): upload patterns to slots, select one per exposure.

#include <chrono>
#include <cstdint>
#include <opencv2/core.hpp>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {

struct ModulatorLimits {
  int width = 1024;  // device pixels
  int height = 768;
  int slots = 16;  // patterns held on the device
  double fill_factor = 0.92;
  double contrast = 221.0;          // on:off transmittance ratio
  double max_rate_hz = 25.0;        // pattern switches per second
  double switch_latency_ms = 40.0;  // select() to stable pattern
};

class ApertureModulator : public Device {
 public:
  using Device::Device;
  std::string kind() const override { return "aperture_modulator"; }

  virtual ModulatorLimits limits() const = 0;
  // pattern: CV_32FC1 transmittance in [0, 1], any N×N; the device resamples to its grid.
  virtual void upload(int slot, const cv::Mat& pattern) = 0;
  // Show slot; blocks until the pattern is stable (switch latency, rate limit). Returns the host
  // CLOCK_MONOTONIC instant from which the pattern is stable.
  virtual std::int64_t select(int slot) = 0;
  virtual int selected() const = 0;  // -1 before the first select
  // The pattern in a slot as uploaded (empty if none).
  virtual cv::Mat pattern(int slot) const = 0;
};

}  // namespace psfcam::drivers
