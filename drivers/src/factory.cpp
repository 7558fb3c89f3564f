// Builds a Rig from the rig profile. Each device entry names its backend; backends that were not
// compiled in (their package missing at build time) give a clear error.
#include "psfcam/drivers/factory.hpp"

#include "psfcam/drivers/mock/mock.hpp"
#include "psfcam/sim/rig_renderer.hpp"

// ---- hardware backends: one include block per backend ----
// (backend headers are added here, each inside its #ifdef PSFCAM_HAVE_<BACKEND>)
#ifdef PSFCAM_HAVE_ARAVIS
#include "psfcam/drivers/aravis/aravis_camera.hpp"
#endif
#ifdef PSFCAM_HAVE_MODBUS
#include "psfcam/drivers/modbus/modbus_actuator.hpp"
#endif
#ifdef PSFCAM_HAVE_FBDEV
#include "psfcam/drivers/fbdev/fbdev_modulator.hpp"
#endif
#ifdef PSFCAM_HAVE_GPIOD
#include "psfcam/drivers/gpiod/gpiod_trigger.hpp"
#endif
#ifdef PSFCAM_HAVE_USB
#include "psfcam/drivers/usb/rig_controller.hpp"
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
#include "psfcam/drivers/libcamera/libcamera_camera.hpp"
#endif
// ---- end of hardware backends ----

namespace psfcam::drivers {
namespace {

std::string backend_of(const nlohmann::json& cfg, const std::string& device) {
  if (!cfg.is_object() || !cfg.contains("backend") || !cfg["backend"].is_string())
    throw DeviceError(ErrorKind::invalid_setting, device, "devices." + device + ".backend: expected a string",
                      "devices." + device + ".backend");
  return cfg["backend"].get<std::string>();
}

[[noreturn]] void unknown_backend(const std::string& device, const std::string& backend) {
  std::string list;
  for (const auto& b : compiled_backends()) list += (list.empty() ? "" : ", ") + b;
  throw DeviceError(ErrorKind::unsupported, device,
                    "devices." + device + ".backend: '" + backend +
                        "' is not available for this device in this build (compiled backends: " + list + ")",
                    "devices." + device + ".backend");
}

}  // namespace

std::vector<std::string> compiled_backends() {
  std::vector<std::string> b{"mock"};
#ifdef PSFCAM_HAVE_ARAVIS
  b.push_back("aravis");
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
  b.push_back("libcamera");
#endif
#ifdef PSFCAM_HAVE_MODBUS
  b.push_back("modbus");
#endif
#ifdef PSFCAM_HAVE_GPIOD
  b.push_back("gpiod");
#endif
#ifdef PSFCAM_HAVE_USB
  b.push_back("usb");
#endif
#ifdef PSFCAM_HAVE_FBDEV
  b.push_back("fbdev");
#endif
  return b;
}

Rig make_rig(const nlohmann::json& rig) {
  Rig out;
  const nlohmann::json devices = rig.value("devices", nlohmann::json::object());
  auto world = std::make_shared<mock::World>();
  bool any_mock = false;

  for (const auto& [name, cfg] : devices.items()) {
    const std::string backend = backend_of(cfg, name);
    if (name == "camera") {
      if (backend == "mock") {
        out.camera = mock::make_camera(name, cfg, world);
        any_mock = true;
      }
      // ---- hardware camera backends ----
#ifdef PSFCAM_HAVE_ARAVIS
      if (backend == "aravis") out.camera = aravis::make_aravis_camera(name, cfg);
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
      if (backend == "libcamera") out.camera = libcamera_backend::make_libcamera_camera(name, cfg);
#endif
      // ---- end ----
      if (!out.camera) unknown_backend(name, backend);
    } else if (name == "focus") {
      if (backend == "mock") out.focus = mock::make_focus_actuator(name, cfg);
        // ---- hardware focus backends ----
#ifdef PSFCAM_HAVE_MODBUS
      if (backend == "modbus") out.focus = modbus::make_modbus_focus_actuator(name, cfg);
#endif
#ifdef PSFCAM_HAVE_USB
      if (backend == "usb")
        out.focus = usb::make_usb_focus_actuator(name, cfg, usb::shared_rig_controller(cfg, name));
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
      // The camera's VCM: "camera" sorts before "focus", so the camera exists by now.
      if (backend == "libcamera") out.focus = libcamera_backend::make_libcamera_lens(name, cfg);
#endif
      // ---- end ----
      if (!out.focus) unknown_backend(name, backend);
    } else if (name == "aperture") {
      if (backend == "mock") out.aperture = mock::make_aperture_modulator(name, cfg);
        // ---- hardware aperture backends ----
#ifdef PSFCAM_HAVE_FBDEV
      if (backend == "fbdev") out.aperture = fbdev::make_fbdev_modulator(name, cfg);
#endif
#ifdef PSFCAM_HAVE_USB
      if (backend == "usb")
        out.aperture = usb::make_usb_aperture_modulator(name, cfg, usb::shared_rig_controller(cfg, name));
#endif
      // ---- end ----
      if (!out.aperture) unknown_backend(name, backend);
    } else if (name == "trigger") {
      if (backend == "mock") out.trigger = mock::make_trigger_io(name, cfg, world);
        // ---- hardware trigger backends ----
#ifdef PSFCAM_HAVE_GPIOD
      if (backend == "gpiod") out.trigger = gpiod::make_gpiod_trigger(name, cfg);
#endif
#ifdef PSFCAM_HAVE_USB
      if (backend == "usb")
        out.trigger = usb::make_usb_trigger_io(name, cfg, usb::shared_rig_controller(cfg, name));
#endif
      // ---- end ----
      if (!out.trigger) unknown_backend(name, backend);
    } else if (name == "diffuser") {
      if (backend == "mock") out.diffuser = mock::make_diffuser(name, cfg);
      // ---- hardware diffuser backends ----
      // ---- end ----
      if (!out.diffuser) unknown_backend(name, backend);
    } else {
      throw DeviceError(
          ErrorKind::invalid_setting, name,
          "devices." + name + ": unknown device (expected camera, focus, aperture, trigger, diffuser)",
          "devices." + name);
    }
  }
  if (!out.camera)
    throw DeviceError(ErrorKind::invalid_setting, "camera", "devices.camera: every rig needs a camera",
                      "devices.camera");

  // The mock trigger io's position pulses follow a mock actuator even behind a real camera.
  world->focus = out.focus ? mock::as_mock(out.focus.get()) : nullptr;
  world->aperture = out.aperture ? mock::as_mock(out.aperture.get()) : nullptr;
  world->diffuser = out.diffuser ? mock::as_mock(out.diffuser.get()) : nullptr;
  if (any_mock) world->renderer = sim::make_rig_renderer(rig);
  out.mock_world = world;
  return out;
}

}  // namespace psfcam::drivers
