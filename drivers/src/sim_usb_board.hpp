#pragma once
// A USB rig controller board simulated on the mock world's wiring, behind the USB backend's
// transport seam: the USB driver runs as with a board (framing, CRC, request/reply, the board
// clock's mapping, edge events), while the board answers from a model. Rig profile: each of the
// board's devices says "transport": "sim" (and the same identity, as on a board); the board's
// settings may sit in any of them (each key in one, or the same value in each):
//   "trigger": {"backend": "usb", "transport": "sim", "lines": [...as on a board...],
//               "sim_wiring": {"camera_trigger": 3, "camera_strobe": 4, "trigger_latency_us": 2,
//                              "strobe_latency_us": 3, "loopback": [[0, 2]],
//                              "loopback_latency_us": 35},
//               "sim_board": {"min_mm": 0, "max_mm": 0.5, "max_speed_mm_s": 20,
//                             "max_accel_mm_s2": 2000, "latency_ms": 1, "pattern_slots": 16,
//                             "lcos_width": 128, "lcos_height": 128, "switch_us": 5000,
//                             "lines": 8, "uptime_s": 5, "usb_latency_us": 50}}
// A pulse (or a rising level) on line `camera_trigger` reaches the camera's trigger input after
// its latency; the camera's exposure-active output gives a rising EDGE event on line
// `camera_strobe`, stamped on the board's clock (which counts from the board's boot, `uptime_s`
// before the rig was built). Outputs listed in `loopback` as [output, input] pairs are looped
// back to their input (rising and falling edges) for the latency probe. The voice coil moves
// with trapezoidal kinematics at the commanded speed (at most max_speed_mm_s) after `latency_ms`;
// each USB transfer takes `usb_latency_us` each way.
#if defined(PSFCAM_HAVE_USB)
#include <memory>
#include <nlohmann/json.hpp>

#include "psfcam/drivers/mock/mock.hpp"
#include "psfcam/drivers/usb/rig_controller.hpp"

namespace psfcam::drivers {

// `cfg` holds "sim_wiring" and "sim_board" (the board's settings gathered from its devices).
std::unique_ptr<usb::UsbTransport> make_sim_usb_board(const nlohmann::json& cfg,
                                                      std::shared_ptr<mock::World> world);

}  // namespace psfcam::drivers
#endif
