#pragma once
// A libcamera sensor pipeline simulated on the mock world, behind the libcamera backend's
// CameraSession seam: the libcamera camera and its VCM lens run as on a board (requests with
// per-request controls, metadata, sequence numbers, buffer recycling, raw unpacking), while the
// frames are rendered by the rig simulator from the mock world as the mock camera's are. Rig
// profile:
//   "camera": {"backend": "libcamera", "session": "sim", "id": "sim-imx",
//              "sim_sensor": {"model": "simulated imx", "width": 1280, "height": 1024,
//                             "pixel_formats": ["SRGGB10_CSI2P", "SRGGB12_CSI2P"],
//                             "min_exposure_us": 20, "max_exposure_us": 200000, "max_gain": 16,
//                             "max_frame_rate_hz": 120, "lens": true, "min_dioptre": 0,
//                             "max_dioptre": 10, "buffers": 4, "readout_ms": 1,
//                             "control_latency_frames": {"exposure": 2, "gain": 1, "lens": 1},
//                             "faults": {"drop_sequences": [12]}}}
// The sensor exposes on its own frame clock, whose period is the FrameDurationLimits in force (the
// first exposure a frame after the stream starts); a control set in request n is applied to the
// frame that completes request n + L (L per control, as a pipeline's delayed controls do); the
// sensor keeps its values between streams. Each frame
// takes the oldest queued request: an exposure with no request queued, or whose sequence number
// is listed in faults.drop_sequences, is lost before a buffer (a gap in the sequence numbers).
// SensorTimestamp is the exposure start on CLOCK_MONOTONIC. The lens is where the frame's
// LensPosition says for the whole exposure (dioptres × the lens entry's mm_per_dioptre, in the
// rig simulator's actuator frame). Every exposure raises the camera's exposure-active output on
// the mock world's wiring (a strobe input on a "sim" gpiod chip or a mock trigger io sees it).
// The image is packed in the negotiated format (MIPI CSI-2 packed by default, lines aligned to 32
// bytes) and unpacked with unpack_raw, as the real session does.
#if defined(PSFCAM_HAVE_LIBCAMERA)
#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <vector>

#include "psfcam/drivers/libcamera/libcamera_camera.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace psfcam::drivers {

// `cfg` is the device entry `name` of the camera (its "id" and "sim_sensor"); `mm_per_dioptre` that
// of the lens entry naming this camera (1 when there is none).
std::unique_ptr<libcamera_backend::CameraSession> make_sim_libcamera_session(
    const std::string& name, const nlohmann::json& cfg, double mm_per_dioptre,
    std::shared_ptr<mock::World> world);

// CV_16UC1 image → a payload in format `f` (the inverse of unpack_raw, stride included).
std::vector<std::uint8_t> pack_raw(const cv::Mat& image, const libcamera_backend::StreamFormat& f);

}  // namespace psfcam::drivers
#endif
