#pragma once
// Mock devices with correct timing: the camera delivers frames at its frame rate with sensor
// timestamps, the actuator follows trapezoidal kinematics with latency and readback noise, the LCoS
// honours its switch latency and rate limit, the diffuser its settle time. The camera renders each
// frame through sim::RigRenderer from the optical state the other mocks were in during the exposure.
// Faults can be injected from the profile or at run time (`device.set {"inject_fault": ...}`).

#include <functional>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>

#include "psfcam/drivers/aperture_modulator.hpp"
#include "psfcam/drivers/camera.hpp"
#include "psfcam/drivers/diffuser.hpp"
#include "psfcam/drivers/focus_actuator.hpp"
#include "psfcam/drivers/trigger_io.hpp"
#include "psfcam/sim/rig_renderer.hpp"

namespace psfcam::drivers::mock {

class MockFocusActuator;
class MockApertureModulator;
class MockDiffuser;

// What the mock camera needs to know about the other mock devices. Borrowed pointers: the Rig
// owns the devices and outlives the world's use by the camera (camera is stopped first).
struct World {
  MockFocusActuator* focus = nullptr;
  MockApertureModulator* aperture = nullptr;
  MockDiffuser* diffuser = nullptr;
  std::shared_ptr<sim::RigRenderer> renderer;

  // Simulated wiring between the mock trigger io and the mock camera (devices.trigger.wiring): an
  // edge reaching the camera's trigger input at an instant, and the camera's exposure-active
  // output going high at an instant. Each end installs its function and clears it when destroyed;
  // unwired ends stay empty and the edges go nowhere, as on a rig with the cable missing.
  std::mutex wiring_m;
  std::function<void(std::int64_t)> camera_trigger_in;  // installed by the camera
  std::function<void(std::int64_t)> camera_strobe_out;  // installed by the trigger io
  void trigger_camera(std::int64_t t_ns);
  void camera_exposed(std::int64_t t_ns);
};

std::unique_ptr<Camera> make_camera(const std::string& name, const nlohmann::json& cfg,
                                    std::shared_ptr<World> world);
std::unique_ptr<FocusActuator> make_focus_actuator(const std::string& name, const nlohmann::json& cfg);
std::unique_ptr<ApertureModulator> make_aperture_modulator(const std::string& name,
                                                           const nlohmann::json& cfg);
std::unique_ptr<TriggerIo> make_trigger_io(const std::string& name, const nlohmann::json& cfg,
                                           std::shared_ptr<World> world);
std::unique_ptr<Diffuser> make_diffuser(const std::string& name, const nlohmann::json& cfg);

// Exact (noise-free) kinematic position at a CLOCK_MONOTONIC instant; used by the mock camera.
double true_position_at(const MockFocusActuator& focus, std::int64_t t_ns);
// Pattern (CV_32FC1, empty = open) and slot shown at instant t.
std::pair<cv::Mat, int> pattern_at(const MockApertureModulator& aperture, std::int64_t t_ns);
bool diffuser_in_at(const MockDiffuser& diffuser, std::int64_t t_ns);

// The mock behind an interface pointer, or nullptr when the device is another backend.
MockFocusActuator* as_mock(FocusActuator* device);
MockApertureModulator* as_mock(ApertureModulator* device);
MockDiffuser* as_mock(Diffuser* device);

}  // namespace psfcam::drivers::mock
