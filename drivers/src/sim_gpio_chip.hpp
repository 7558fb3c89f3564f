#pragma once
// A GPIO chip simulated on the mock world's wiring, behind the gpiod backend's chip seam: the
// gpiod trigger io runs as on a board (line requests, pulses, edge waits, the kernel's edge
// timestamps), while its lines are wired to the simulated camera. Rig profile:
//   "trigger": {"backend": "gpiod", "chip": "sim", "lines": [...as on a board...],
//               "sim_wiring": {"camera_trigger": 17, "camera_strobe": 27,
//                              "trigger_latency_us": 2, "strobe_latency_us": 3}}
// A rising edge set on offset `camera_trigger` reaches the camera's trigger input after its
// latency; the camera's exposure-active output gives a rising edge on offset `camera_strobe`,
// stamped on CLOCK_MONOTONIC as the kernel stamps line events. Other outputs are looped back to
// the other inputs after `loopback_latency_us` (35), as the latency probe's loop expects.
#if defined(PSFCAM_HAVE_GPIOD)
#include <memory>
#include <nlohmann/json.hpp>

#include "psfcam/drivers/gpiod/gpiod_trigger.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace psfcam::drivers {

std::unique_ptr<gpiod::GpioChip> make_sim_gpio_chip(const nlohmann::json& cfg,
                                                    std::shared_ptr<mock::World> world);

}  // namespace psfcam::drivers
#endif
