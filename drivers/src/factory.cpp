// Builds a Rig from the rig profile. Each device entry names its backend; backends that were not
// compiled in (their package missing at build time) give a clear error.
#include "psfcam/drivers/factory.hpp"

#include <cstdio>
#include <map>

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
#include "sim_gpio_chip.hpp"
#endif
#ifdef PSFCAM_HAVE_USB
#include "psfcam/drivers/usb/rig_controller.hpp"
#include "sim_usb_board.hpp"
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
#include "psfcam/drivers/libcamera/libcamera_camera.hpp"
#include "sim_libcamera_session.hpp"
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

namespace {

// What the device entries build that is not a device: the mock world the mock devices share,
// whether any mock device (or simulated sensor) needs the rig simulator's renderer, the settings
// of each simulated USB board (by board identity), gathered from all its devices before the first
// one connects, and the mm_per_dioptre of each libcamera lens (by the camera_id it names).
struct MockWiring {
  std::shared_ptr<mock::World> world = std::make_shared<mock::World>();
  bool any_mock = false;
  std::map<std::string, nlohmann::json> usb_sim_boards;
  std::map<std::string, double> libcamera_mm_per_dioptre;
};

// Whether a hardware backend runs on its simulated device: devices.<name>.<key> is `real` (the
// default, also when absent) or "sim"; anything else is refused naming the field.
[[maybe_unused]] bool simulated(const std::string& name, const nlohmann::json& cfg, const char* key,
                                const char* real) {
  if (!cfg.contains(key)) return false;
  const auto& v = cfg[key];
  if (v == "sim") return true;
  if (v == real) return false;
  const std::string field = "devices." + name + "." + key;
  throw DeviceError(ErrorKind::invalid_setting, name,
                    field + ": expected \"" + real + "\" (the default) or \"sim\"", field);
}

#ifdef PSFCAM_HAVE_USB
bool usb_sim_transport(const std::string& name, const nlohmann::json& cfg) {
  return simulated(name, cfg, "transport", "libusb");
}

// A simulated board's "sim_wiring" and "sim_board" settings from every device naming it: each key
// from one device, or the same value in each.
void gather_usb_sim_boards(const nlohmann::json& devices, MockWiring& out) {
  for (const auto& [name, cfg] : devices.items()) {
    if (!cfg.is_object() || cfg.value("backend", "") != "usb" || !usb_sim_transport(name, cfg)) continue;
    nlohmann::json& board = out.usb_sim_boards[usb::parse_usb_identity(name, cfg).key()];
    for (const char* section : {"sim_wiring", "sim_board"}) {
      if (!cfg.contains(section)) continue;
      if (!cfg[section].is_object())
        throw DeviceError(ErrorKind::invalid_setting, name,
                          "devices." + name + "." + section + ": expected an object",
                          "devices." + name + "." + section);
      for (const auto& [key, value] : cfg[section].items()) {
        nlohmann::json& slot = board[section][key];
        if (!slot.is_null() && slot != value)
          throw DeviceError(ErrorKind::invalid_setting, name,
                            "devices." + name + "." + section + "." + key +
                                ": another device of this simulated board sets it otherwise",
                            "devices." + name + "." + section + "." + key);
        slot = value;
      }
    }
  }
}

// The board a usb device names: over libusb, or simulated on this rig's mock world (one
// simulated board per identity and rig, shared by its devices as a real board is).
std::shared_ptr<usb::RigController> usb_rig(const std::string& name, const nlohmann::json& cfg,
                                            MockWiring& mock_wiring) {
  if (!usb_sim_transport(name, cfg)) return usb::shared_rig_controller(cfg, name);
  nlohmann::json board = mock_wiring.usb_sim_boards[usb::parse_usb_identity(name, cfg).key()];
  if (!board.is_object()) board = nlohmann::json::object();  // no device set any: the defaults
  const std::shared_ptr<mock::World> world = mock_wiring.world;
  char scope[32];
  std::snprintf(scope, sizeof scope, "sim@%p/", static_cast<const void*>(world.get()));
  return usb::shared_rig_controller(
      cfg, name, scope, [board, world](const usb::UsbIdentity&) { return make_sim_usb_board(board, world); });
}
#endif

#ifdef PSFCAM_HAVE_LIBCAMERA
bool libcamera_sim_session(const std::string& name, const nlohmann::json& cfg) {
  return simulated(name, cfg, "session", "libcamera");
}

// Each libcamera lens's mm_per_dioptre by the camera it names: a simulated sensor renders its
// LensPosition in the rig simulator's millimetres.
void gather_libcamera_lenses(const nlohmann::json& devices, MockWiring& out) {
  for (const auto& [name, cfg] : devices.items()) {
    if (!cfg.is_object() || cfg.value("backend", "") != "libcamera" || name == "camera") continue;
    const auto& k = cfg.contains("mm_per_dioptre") ? cfg["mm_per_dioptre"] : nlohmann::json(1.0);
    if (k.is_number()) out.libcamera_mm_per_dioptre[cfg.value("camera_id", std::string())] = k.get<double>();
  }
}

// "session": "sim": the libcamera driver on a sensor pipeline simulated on the mock world (its
// frames rendered by the rig simulator, its strobe on the world's wiring).
std::unique_ptr<Camera> make_libcamera(const std::string& name, const nlohmann::json& cfg,
                                       MockWiring& mock_wiring) {
  if (!libcamera_sim_session(name, cfg)) return libcamera_backend::make_libcamera_camera(name, cfg);
  const auto& lenses = mock_wiring.libcamera_mm_per_dioptre;
  auto lens = lenses.find(cfg.value("id", std::string()));
  if (lens == lenses.end()) lens = lenses.find("");  // a lens entry without camera_id: the only camera
  const double mm_per_dioptre = lens != lenses.end() ? lens->second : 1.0;
  mock_wiring.any_mock = true;
  return libcamera_backend::make_libcamera_camera(
      name, cfg, make_sim_libcamera_session(name, cfg, mm_per_dioptre, mock_wiring.world));
}
#endif

std::unique_ptr<Camera> make_camera(const std::string& name, const nlohmann::json& cfg,
                                    const std::string& backend, MockWiring& mock_wiring) {
  std::unique_ptr<Camera> camera;
  if (backend == "mock") {
    camera = mock::make_camera(name, cfg, mock_wiring.world);
    mock_wiring.any_mock = true;
  }
  // ---- hardware camera backends ----
#ifdef PSFCAM_HAVE_ARAVIS
  if (backend == "aravis") camera = aravis::make_aravis_camera(name, cfg);
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
  if (backend == "libcamera") camera = make_libcamera(name, cfg, mock_wiring);
#endif
  // ---- end ----
  if (!camera) unknown_backend(name, backend);
  return camera;
}

std::unique_ptr<FocusActuator> make_focus(const std::string& name, const nlohmann::json& cfg,
                                          const std::string& backend,
                                          [[maybe_unused]] MockWiring& mock_wiring) {
  std::unique_ptr<FocusActuator> focus;
  if (backend == "mock") focus = mock::make_focus_actuator(name, cfg);
    // ---- hardware focus backends ----
#ifdef PSFCAM_HAVE_MODBUS
  if (backend == "modbus") focus = modbus::make_modbus_focus_actuator(name, cfg);
#endif
#ifdef PSFCAM_HAVE_USB
  if (backend == "usb") focus = usb::make_usb_focus_actuator(name, cfg, usb_rig(name, cfg, mock_wiring));
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
  // The camera's VCM: "camera" sorts before "focus", so the camera exists by now.
  if (backend == "libcamera") focus = libcamera_backend::make_libcamera_lens(name, cfg);
#endif
  // ---- end ----
  if (!focus) unknown_backend(name, backend);
  return focus;
}

std::unique_ptr<ApertureModulator> make_aperture(const std::string& name, const nlohmann::json& cfg,
                                                 const std::string& backend,
                                                 [[maybe_unused]] MockWiring& mock_wiring) {
  std::unique_ptr<ApertureModulator> aperture;
  if (backend == "mock") aperture = mock::make_aperture_modulator(name, cfg);
    // ---- hardware aperture backends ----
#ifdef PSFCAM_HAVE_FBDEV
  if (backend == "fbdev") aperture = fbdev::make_fbdev_modulator(name, cfg);
#endif
#ifdef PSFCAM_HAVE_USB
  if (backend == "usb")
    aperture = usb::make_usb_aperture_modulator(name, cfg, usb_rig(name, cfg, mock_wiring));
#endif
  // ---- end ----
  if (!aperture) unknown_backend(name, backend);
  return aperture;
}

std::unique_ptr<TriggerIo> make_trigger(const std::string& name, const nlohmann::json& cfg,
                                        const std::string& backend, MockWiring& mock_wiring) {
  std::unique_ptr<TriggerIo> trigger;
  if (backend == "mock") trigger = mock::make_trigger_io(name, cfg, mock_wiring.world);
    // ---- hardware trigger backends ----
#ifdef PSFCAM_HAVE_GPIOD
  // "chip": "sim": the gpiod driver on a chip simulated on the mock camera's wiring.
  if (backend == "gpiod")
    trigger = cfg.value("chip", "") == "sim"
                  ? gpiod::make_gpiod_trigger(name, cfg, make_sim_gpio_chip(cfg, mock_wiring.world))
                  : gpiod::make_gpiod_trigger(name, cfg);
#endif
#ifdef PSFCAM_HAVE_USB
  // "transport": "sim": the USB driver on a board simulated on the mock camera's wiring.
  if (backend == "usb") trigger = usb::make_usb_trigger_io(name, cfg, usb_rig(name, cfg, mock_wiring));
#endif
  // ---- end ----
  if (!trigger) unknown_backend(name, backend);
  return trigger;
}

std::unique_ptr<Diffuser> make_diffuser(const std::string& name, const nlohmann::json& cfg,
                                        const std::string& backend) {
  std::unique_ptr<Diffuser> diffuser;
  if (backend == "mock") diffuser = mock::make_diffuser(name, cfg);
  // ---- hardware diffuser backends ----
  // ---- end ----
  if (!diffuser) unknown_backend(name, backend);
  return diffuser;
}

// One devices.<name> entry into its slot of the rig, by the backend it names.
void add_device(Rig& out, const std::string& name, const nlohmann::json& cfg, MockWiring& mock_wiring) {
  const std::string backend = backend_of(cfg, name);
  if (name == "camera") {
    out.camera = make_camera(name, cfg, backend, mock_wiring);
  } else if (name == "focus") {
    out.focus = make_focus(name, cfg, backend, mock_wiring);
  } else if (name == "aperture") {
    out.aperture = make_aperture(name, cfg, backend, mock_wiring);
  } else if (name == "trigger") {
    out.trigger = make_trigger(name, cfg, backend, mock_wiring);
  } else if (name == "diffuser") {
    out.diffuser = make_diffuser(name, cfg, backend);
  } else {
    throw DeviceError(
        ErrorKind::invalid_setting, name,
        "devices." + name + ": unknown device (expected camera, focus, aperture, trigger, diffuser)",
        "devices." + name);
  }
}

}  // namespace

Rig make_rig(const nlohmann::json& rig) {
  Rig out;
  const nlohmann::json devices = rig.value("devices", nlohmann::json::object());
  MockWiring mock_wiring;
#ifdef PSFCAM_HAVE_USB
  if (devices.is_object()) gather_usb_sim_boards(devices, mock_wiring);
#endif
#ifdef PSFCAM_HAVE_LIBCAMERA
  if (devices.is_object()) gather_libcamera_lenses(devices, mock_wiring);
#endif
  for (const auto& [name, cfg] : devices.items()) add_device(out, name, cfg, mock_wiring);
  if (!out.camera)
    throw DeviceError(ErrorKind::invalid_setting, "camera", "devices.camera: every rig needs a camera",
                      "devices.camera");

  // The mock trigger io's position pulses follow a mock actuator even behind a real camera.
  const std::shared_ptr<mock::World>& world = mock_wiring.world;
  world->focus = out.focus ? mock::as_mock(out.focus.get()) : nullptr;
  world->aperture = out.aperture ? mock::as_mock(out.aperture.get()) : nullptr;
  world->diffuser = out.diffuser ? mock::as_mock(out.diffuser.get()) : nullptr;
  if (mock_wiring.any_mock) world->renderer = sim::make_rig_renderer(rig);
  out.mock_world = world;
  return out;
}

}  // namespace psfcam::drivers
