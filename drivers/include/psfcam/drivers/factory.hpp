#pragma once
// Build devices from the rig profile's "devices" section. Each entry names its backend:
//   {"backend": "mock", ...}  {"backend": "aravis", "id": "..."}  {"backend": "modbus", ...}
// Backends compiled out (package missing) give a clear DeviceError(unsupported).

#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "psfcam/drivers/aperture_modulator.hpp"
#include "psfcam/drivers/camera.hpp"
#include "psfcam/drivers/diffuser.hpp"
#include "psfcam/drivers/focus_actuator.hpp"
#include "psfcam/drivers/trigger_io.hpp"

namespace psfcam::drivers {

// The set of devices one rig has. Any but the camera may be absent.
struct Rig {
  std::unique_ptr<Camera> camera;
  std::unique_ptr<FocusActuator> focus;
  std::unique_ptr<ApertureModulator> aperture;
  std::unique_ptr<TriggerIo> trigger;
  std::unique_ptr<Diffuser> diffuser;
  // Shared state mock devices use to tell the simulated camera the optical state (null otherwise).
  std::shared_ptr<void> mock_world;
};

// `rig` is the whole rig profile (optics + devices); backends read what they need.
Rig make_rig(const nlohmann::json& rig);

std::vector<std::string> compiled_backends();

}  // namespace psfcam::drivers
