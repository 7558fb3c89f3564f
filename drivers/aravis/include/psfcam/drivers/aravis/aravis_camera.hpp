#pragma once
// Aravis (GigE Vision / USB3 Vision) camera backend, and the pure helpers it is built from.
//
// Rig profile entry:
//   "camera": {"backend": "aravis", "id": "Aravis-Fake-GV01"}          (Aravis device id)
//             {"backend": "aravis", "serial": "GV01"}                  (serial number, found by discovery)
//             {"backend": "aravis", "address": "192.168.1.20"}         (IP address, opened directly)
//   optional: "buffer_timeout_ms", "packet_size", "packet_resend" (bool), "bit_depth" (8/10/12/16),
//             "control_probe_ms" (how long without frames before wait_frame checks the control link).

#include <cstddef>
#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>

#include "psfcam/drivers/camera.hpp"

namespace psfcam::drivers::aravis {

struct AravisCameraConfig {
  std::string id;                // Aravis device id ("Vendor-Model-Serial" or "Vendor-Serial")
  std::string serial;            // matched against discovered devices' serial numbers
  std::string address;           // IP address: opened without discovery
  int bit_depth = 12;            // 8 → Mono8, 10 → Mono10, 12 → Mono12, 16 → Mono16
  bool bit_depth_given = false;  // else the camera's current mono format (or its deepest) is kept
  int packet_size = 0;           // GVSP packet size in bytes; 0 = negotiate (auto packet size)
  bool packet_resend = true;
  int control_probe_ms = 500;
};

// Reads the rig-profile entry; throws DeviceError(invalid_setting) naming the field.
AravisCameraConfig parse_aravis_config(const std::string& device, const nlohmann::json& cfg);

// GenICam PFNC name of the mono format carrying `bit_depth` significant bits, or empty.
std::string mono_pixel_format(int bit_depth);

// Copies one mono payload into `out` (CV_16UC1, height×width), keeping the low `bit_depth` bits
// significant. Supported: Mono8, Mono10, Mono12, Mono16 (little-endian, one pixel per 16-bit word
// for 10/12) and Mono12Packed (GigE Vision packing: 2 pixels in 3 bytes). Throws std::invalid_argument
// when the payload is too short for the geometry or the format is not a mono format we know.
void unpack_mono(const std::uint8_t* data, std::size_t size, const std::string& pixel_format, int width,
                 int height, cv::Mat& out);

// Turns the camera's block ids into a 64-bit frame counter and counts the frames that never arrived.
// GigE Vision 1.x block ids are 16 bits, skip 0 and wrap from 65535 to 1; GigE Vision 2 and USB3
// Vision ids are 64 bits. An id that goes backwards by more than a wrap means the camera restarted
// its counter (reconnect, acquisition restart): it is not counted as a drop.
class FrameIdTracker {
 public:
  struct Step {
    std::uint64_t frame_id = 0;  // unwrapped
    std::uint64_t missed = 0;    // frames between the previous id and this one
    bool restarted = false;
  };
  Step observe(std::uint64_t raw_id);
  // A new stream: ids are taken as the camera gives them again.
  void reset() {
    have_last_ = false;
    epoch_offset_ = 0;
  }

 private:
  bool have_last_ = false;
  std::uint64_t last_raw_ = 0;
  std::uint64_t last_unwrapped_ = 0;
  std::uint64_t epoch_offset_ = 0;
};

// Converts a host CLOCK_REALTIME instant to CLOCK_MONOTONIC using a simultaneous pair of readings
// (Aravis stamps buffers with the realtime clock; the session format wants both).
std::int64_t realtime_to_monotonic_ns(std::int64_t realtime_ns, std::int64_t now_realtime_ns,
                                      std::int64_t now_monotonic_ns);

std::unique_ptr<Camera> make_aravis_camera(const std::string& name, const nlohmann::json& cfg);

}  // namespace psfcam::drivers::aravis
