#pragma once
// device.set's settings checked against the device's own limits before its driver sees them: every
// key the device's kind knows, with its type (number, integer, string, boolean) and its range from
// the device (CameraLimits, ActuatorLimits, ModulatorLimits). The driver then refuses what its
// backend does not support (e.g. bit_depth on the mock camera) and applies the rest.

#include <nlohmann/json.hpp>

#include "psfcam/daemon/errors.hpp"
#include "psfcam/drivers/factory.hpp"

namespace psfcam::daemon {

// Throws CaptureError(invalid_params) with field "params.settings.<key>" and data {device},
// naming the first bad key: not an object, a key the kind does not have, the wrong type or out of
// range.
// `inject_fault` is a setting of the mock backend only (the test rigs' fault injection): a string
// here, its values checked by the mock device.
void check_device_settings(const drivers::Rig& rig, const drivers::Device& device,
                           const nlohmann::json& settings);

}  // namespace psfcam::daemon
