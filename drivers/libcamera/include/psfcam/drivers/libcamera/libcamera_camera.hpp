#pragma once
// libcamera backend (Debian 12's libcamera 0.0.3): a raw or mono stream, one request per frame with
// per-request controls (ExposureTime, AnalogueGain, LensPosition), SensorTimestamp and per-frame
// metadata. The camera's VCM, when it has one, is a FocusActuator stepping LensPosition per request.
//
// Rig profile entries:
//   "camera": {"backend": "libcamera", "id": "/base/soc/i2c0mux/i2c@1/imx477@1a", "role": "raw",
//              "buffers": 6, "control_latency_frames": {"exposure": 2, "gain": 1, "lens": 1}}
//             ("id" may be omitted: the first camera; "role": "raw" or "mono")
//   "focus":  {"backend": "libcamera", "camera_id": <same id>, "mm_per_dioptre": 0.05,
//              "min_dioptre": 0, "max_dioptre": 15, "max_speed_dioptre_s": 50}
// Control latency: a value set in request n shows in the metadata of frame n + L. L is measured
// from the metadata as frames arrive (describe() reports it) and each control is submitted L
// requests ahead of the frame it is meant for; until measured, the profile's value is used.

#include <chrono>
#include <cstdint>
#include <deque>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "psfcam/drivers/camera.hpp"
#include "psfcam/drivers/focus_actuator.hpp"

namespace psfcam::drivers::libcamera_backend {

// What one request asks the sensor to do.
struct RequestControls {
  std::optional<std::int32_t> exposure_us;
  std::optional<float> analogue_gain;  // linear
  std::optional<float> lens_dioptre;
  std::optional<std::int64_t> frame_duration_us;  // FrameDurationLimits {d, d}: fixes the frame rate
};

// One completed request: the image and what the sensor reports it did.
struct CompletedFrame {
  bool ok = true;
  std::uint32_t sequence = 0;            // sensor frame sequence: a gap is a drop
  std::int64_t sensor_timestamp_ns = 0;  // SensorTimestamp (CLOCK_MONOTONIC, start of exposure)
  std::int64_t host_monotonic_ns = 0;
  std::optional<std::int32_t> exposure_us;
  std::optional<float> analogue_gain;
  std::optional<float> lens_dioptre;
  cv::Mat image;  // CV_16UC1
};

struct SensorInfo {
  std::string id, model;
  int max_width = 0, max_height = 0, bit_depth = 0;
  std::int32_t min_exposure_us = 1, max_exposure_us = 1'000'000;
  float min_gain = 1, max_gain = 16;
  double max_frame_rate_hz = 120;
  bool has_lens = false;
  float min_dioptre = 0, max_dioptre = 0;
  std::vector<std::string> pixel_formats;
};

struct StreamFormat {
  int width = 0, height = 0, stride = 0;
  std::string pixel_format;  // libcamera name: R8, R12, SRGGB12, SRGGB10_CSI2P, ...
};

// The seam over libcamera: the real one wraps CameraManager/Camera/Request; tests use a fake.
class CameraSession {
 public:
  virtual ~CameraSession() = default;
  virtual SensorInfo open(const std::string& id) = 0;  // empty id: the first camera
  virtual void close() = 0;
  // Negotiates the stream (role "raw" or "mono"); returns what was agreed.
  virtual StreamFormat configure(const std::string& role, int width, int height, int bit_depth) = 0;
  virtual void start(std::size_t buffers) = 0;
  virtual void stop() = 0;
  // Queues one request (a free buffer must exist: the session recycles completed ones).
  virtual bool queue(const RequestControls& controls) = 0;
  virtual std::optional<CompletedFrame> wait(std::chrono::milliseconds timeout) = 0;
  virtual bool disconnected() const = 0;
};

std::unique_ptr<CameraSession> make_libcamera_session();

// Raw payload → CV_16UC1 (low bits significant): 8-bit, unpacked 10/12/16-bit little-endian words,
// MIPI CSI-2 packed 10-bit (4 pixels in 5 bytes) and 12-bit (2 pixels in 3 bytes). Bayer data is
// delivered as it is (one mosaic sample per pixel). Throws std::invalid_argument.
void unpack_raw(const std::uint8_t* data, std::size_t size, const StreamFormat& f, cv::Mat& out);
int bit_depth_of_format(const std::string& pixel_format);

// Measures, per control, how many frames after its request a new value shows in the metadata.
class ControlLatencyTracker {
 public:
  explicit ControlLatencyTracker(int assumed_frames) : assumed_(assumed_frames) {}
  // A request that changes the control to `value` was queued as request index `request`.
  void requested(std::uint64_t request, double value);
  // Frame of request index `request` came back with the control at `value`.
  void observed(std::uint64_t request, double value);
  // Measured latency (median of the changes seen), else the assumed one.
  int latency_frames() const;
  int samples() const { return static_cast<int>(measured_.size()); }

 private:
  int assumed_;
  std::optional<double> last_requested_;
  std::deque<std::pair<std::uint64_t, double>> pending_;
  std::vector<int> measured_;
};

std::unique_ptr<Camera> make_libcamera_camera(const std::string& name, const nlohmann::json& cfg);
std::unique_ptr<Camera> make_libcamera_camera(const std::string& name, const nlohmann::json& cfg,
                                              std::unique_ptr<CameraSession> session);
// The VCM of a libcamera camera made by make_libcamera_camera (matched by "camera_id", or the only
// one). Throws DeviceError(invalid_setting) when there is no such camera or it has no lens.
std::unique_ptr<FocusActuator> make_libcamera_lens(const std::string& name, const nlohmann::json& cfg);

}  // namespace psfcam::drivers::libcamera_backend
