#pragma once
// One interface for the four ways a sweep's exposures are timed against the actuator (the rig
// profile's sync.strategy). Each strategy configures the camera, starts the ramp and its exposure
// source so that slot 0 is exposed as the run-up ends, and says for every frame which slot it is
// and when (host CLOCK_MONOTONIC) its exposure began:
//   free_run           camera free-runs; instants from its timestamps through a clock map fitted
//                      on frame arrivals (estimated: errs late by the fastest transfer)
//   host_trigger       a dedicated thread fires software or line triggers at the planned instants
//   controller_master  the rig controller pulses the camera's trigger input at the planned
//                      actuator positions; the daemon matches one frame per pulse
//   camera_master      camera free-runs; its strobe is timestamped on a GPIO input, the ramp starts
//                      on that clock and frames are matched to strobe edges by sequence

#include <cstdint>
#include <functional>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "psfcam/daemon/errors.hpp"
#include "psfcam/daemon/sync/slot_verifier.hpp"
#include "psfcam/daemon/sync/sync_config.hpp"
#include "psfcam/drivers/camera.hpp"
#include "psfcam/drivers/focus_actuator.hpp"
#include "psfcam/drivers/trigger_io.hpp"

namespace psfcam::daemon::sync {

// The planned exposure starts on the host clock: slot i at first_start_ns + i · period_ns.
struct SweepTimeline {
  std::int64_t first_start_ns = 0, period_ns = 1, exposure_ns = 0;
  int slots = 0;
  std::int64_t start(int i) const { return first_start_ns + static_cast<std::int64_t>(i) * period_ns; }
  std::int64_t end() const { return start(slots - 1) + exposure_ns; }
  // The slot whose planned start is nearest to t (may be < 0 or >= slots).
  int nearest(std::int64_t t) const;
};

// What a strategy needs from the sweep: devices and the plan.
struct SweepArm {
  drivers::Camera& camera;
  drivers::FocusActuator& focus;
  drivers::TriggerIo* trigger = nullptr;
  int slots = 0;
  double frame_rate_hz = 0, exposure_us = 0;
  double run_up_s = 0, run_out_end_mm = 0, speed_mm_s = 0;
  std::vector<double> exposure_start_mm;  // actuator position at each slot's exposure start
  std::function<void(const std::string& code, const std::string& message)> warn;
};

struct Placement {
  int slot = -1;        // < 0: before the sweep; >= slots: after it; -1 also when the frame matches nothing
  bool matched = true;  // false: the frame matches no trigger, pulse or strobe edge
  std::int64_t exposure_start_ns = 0;
};

class SweepSync {
 public:
  virtual ~SweepSync() = default;
  virtual Strategy strategy() const = 0;
  // The camera's trigger settings for this strategy; throws CaptureError when the rig lacks a line
  // or capability the strategy needs.
  virtual void configure(drivers::CameraSettings& cs, const SweepArm& arm) = 0;
  // Camera streaming, actuator at rest at the run-up start: starts the ramp and the exposure
  // source. Throws CaptureError(device_error) when the wiring gives no edges.
  virtual SweepTimeline start(const SweepArm& arm) = 0;
  virtual Placement place(const drivers::Frame& f) = 0;
  // Host instant after which no further exposure of this sweep can happen.
  virtual std::int64_t last_exposure_ns() const = 0;
  // Stops the strategy's threads and pulses; flags on the verifier what only it saw (a trigger
  // fired with no frame: a missed trigger).
  virtual void finish(SlotVerifier& verifier) = 0;
  // {strategy, timing, clock_map, trigger_jitter_us {p50, p99, max}, realtime, warnings}.
  virtual nlohmann::json report() const = 0;
};

std::unique_ptr<SweepSync> make_sweep_sync(const SyncConfig& cfg);

// Percentiles of |x| (p in 0..100); NaN when empty.
double percentile_abs(std::vector<double> x, double p);

}  // namespace psfcam::daemon::sync
