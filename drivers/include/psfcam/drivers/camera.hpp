#pragma once
// Camera interface: configure, stream into pre-allocated buffers, timestamped frames.

#include <chrono>
#include <cstdint>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {

enum class TriggerMode { free_run, software, external };
const char* to_string(TriggerMode mode);
std::optional<TriggerMode> trigger_mode_from_string(const std::string& s);

struct CameraSettings {
  int width = 1280;
  int height = 1024;
  int bit_depth = 12;  // significant bits; frames are always delivered as CV_16UC1
  double exposure_us = 5000.0;
  double gain_db = 0.0;
  double frame_rate_hz = 60.0;
  TriggerMode trigger = TriggerMode::free_run;
  std::string trigger_source = "Software";  // "Software", "Line0", ...
};

struct CameraLimits {
  int max_width = 1280;
  int max_height = 1024;
  double min_exposure_us = 10.0;
  double max_exposure_us = 1e6;
  double max_gain_db = 24.0;
  double max_frame_rate_hz = 120.0;
  int bit_depth = 12;
};

// One captured frame. The image is CV_16UC1 with `bit_depth` significant (low) bits.
struct Frame {
  cv::Mat image;
  std::uint64_t frame_id = 0;  // camera's own counter: a gap is a dropped frame
  // Camera clock, at the start of exposure. Never assumed to be the host's: the sequencer maps it
  // (daemon/sync/clock_map.hpp).
  std::int64_t sensor_timestamp_ns = 0;
  std::int64_t host_monotonic_ns = 0;  // host CLOCK_MONOTONIC when the buffer reached the host
  std::int64_t host_realtime_ns = 0;   // host CLOCK_REALTIME at the same instant
  double exposure_us = 0.0;
  double gain_db = 0.0;
};

struct CameraCounters {
  std::uint64_t delivered = 0;
  std::uint64_t dropped = 0;    // frame-id gaps and frames the camera reported lost
  std::uint64_t underruns = 0;  // no free buffer when a frame arrived
  std::uint64_t missing_packets = 0;
  std::uint64_t resent_packets = 0;
  std::uint64_t timeouts = 0;
};

// One exposure a capture plans (focus travel during it, exposure, gain), in plan order.
struct PlannedExposure {
  double focus_start_mm = 0, focus_end_mm = 0;
  double exposure_us = 0, gain_db = 0;
  std::uint64_t frame_index = 0;
};

// Optional: a camera that can use the plan ahead of the capture (a simulated camera renders the
// planned optical states ahead). Cameras without it ignore plans.
class ExposurePlanHint {
 public:
  virtual ~ExposurePlanHint() = default;
  virtual void prepare(const std::vector<PlannedExposure>& plan) = 0;
};

class Camera : public Device {
 public:
  using Device::Device;
  std::string kind() const override { return "camera"; }

  virtual CameraLimits limits() const = 0;
  virtual CameraSettings settings() const = 0;
  // Validates against limits(); throws DeviceError(invalid_setting, ..., field).
  virtual void configure(const CameraSettings& settings) = 0;

  // Allocates `buffer_count` buffers up front and starts acquisition.
  virtual void start(std::size_t buffer_count) = 0;
  virtual void stop() = 0;
  virtual bool streaming() const = 0;
  // For TriggerMode::software: expose one frame now.
  virtual void software_trigger() = 0;
  // Next frame, or nullopt after `timeout`. Throws DeviceError(lost) when the camera vanished.
  virtual std::optional<Frame> wait_frame(std::chrono::milliseconds timeout) = 0;

  virtual CameraCounters counters() const = 0;
  // The plan hint this camera takes, or nullptr.
  virtual ExposurePlanHint* plan_hint() { return nullptr; }
};

}  // namespace psfcam::drivers
