#pragma once
// The capture sequencer: turns a capture request into a per-frame schedule (capture.plan), and
// runs it on the rig (capture.start): arms the devices, lets the rig's sync strategy
// (daemon/sync/sweep_sync.hpp) lead the exposures, tags every frame and verifies each planned slot
// (daemon/sync/slot_verifier.hpp: missing, duplicate, late, off plan, wrong pattern), applies the
// overflow policy, and streams frames to the session store.

#include <atomic>
#include <cstdint>
#include <functional>
#include <future>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/errors.hpp"
#include "psfcam/daemon/events.hpp"
#include "psfcam/daemon/session_store.hpp"
#include "psfcam/daemon/state_machine.hpp"
#include "psfcam/drivers/factory.hpp"

namespace psfcam::pipeline::sweep {
class StreamingAllInFocus;
}

namespace psfcam::daemon {

// The end of a capture that run_capture left running (CaptureContext::finish_later): the actuator
// parked and the session finished. `meta` is meta.json as it is being written. wait() returns once
// both are over (at once after the first call) and throws, every call, the CaptureError
// run_capture would have thrown when the session could not be finalised.
class CaptureFinishing {
 public:
  CaptureFinishing(nlohmann::json meta, std::shared_future<void> done)
      : meta_(std::move(meta)), done_(std::move(done)) {}
  const nlohmann::json& meta() const { return meta_; }
  void wait() const { done_.get(); }

 private:
  nlohmann::json meta_;
  std::shared_future<void> done_;
};

// A validated capture request (capture.plan / capture.start params).
struct CaptureRequest {
  std::string mode;
  nlohmann::json params =
      nlohmann::json::object();  // validated against capture_modes[mode], defaults applied
  bool overflow_fail = false;
  bool process = true;
  std::string preset;  // the pipeline preset after the capture ("" = the rig profile's pipeline.preset, else
                       // balanced)
};

// Validates params["params"] against the mode schema (CaptureError(invalid_params) naming
// params.params.<key>).
CaptureRequest parse_capture_request(const nlohmann::json& params);

// The schedule and every limit it would break: {mode, feasible, violations, suggestions,
// estimated_time_s, frame_count, frames, derived}. Pure: touches no device.
nlohmann::json plan_capture(const CaptureRequest& req, const config::DaemonConfig& cfg,
                            const drivers::Rig& rig, double free_disk_mb);

struct CaptureContext {
  const config::DaemonConfig& cfg;
  drivers::Rig& rig;
  StateMachine& state;
  SessionStore& store;
  EventBus& events;
  Counters& counters;
  std::string job_id;
  const std::atomic<bool>& cancel;
  std::function<void(double fraction, const std::string& stage)> progress;
  std::function<void(const std::string& session)> on_session;  // the session id, as soon as it exists
  // Blocks until the user calls capture.continue (returns true) or the job is cancelled (false).
  std::function<bool(const std::string& prompt)> wait_for_user;
  // The trigger-to-exposure latency measured before the capture (for system.status); may be empty.
  std::function<void(const nlohmann::json& latency)> on_trigger_latency;
  // Set by a sweep that pushed every frame into the live in-focus accumulation (for the pipeline run).
  std::shared_ptr<pipeline::sweep::StreamingAllInFocus> streamed;
  // Set by the caller when the pipeline runs right after the capture. A sweep that streamed every
  // frame then returns before the rig is parked and the session finalised (the stack synced to
  // disk, meta.json written): both run beside the pipeline, which needs neither, and `finishing`
  // holds them.
  bool finish_later = false;
  std::shared_ptr<CaptureFinishing> finishing{};
  // The parameters the pipeline runs with after the capture: the live path prepares each frame for
  // that run's stabiliser (empty: the defaults).
  nlohmann::json pipeline_params = nlohmann::json::object();
};

// Runs the capture; returns {session, counters, frames, status}. Throws CaptureError on failure
// (device_error for a lost device, limit_exceeded for disk or overflow, cancelled on abort); the
// session, if created, is always finished (complete / incomplete / failed) before it returns.
nlohmann::json run_capture(const CaptureRequest& req, CaptureContext& ctx);

nlohmann::json pattern_to_json(const cv::Mat& pattern);

// Of `gap` frames lost just before a frame exposed (mid-exposure) at `mid_ns`, one frame period
// apart, how many were exposed in [window_begin_ns, window_end_ns] (the ramp): the camera
// free-runs from its start, and frames lost while the stage is still at rest fill no slot.
std::uint64_t lost_frames_in_window(std::uint64_t gap, std::int64_t mid_ns, std::int64_t period_ns,
                                    std::int64_t window_begin_ns, std::int64_t window_end_ns);

// Noise σ (0..1 image range) at a gain from the rig's sensor.noise_calibration (log-linear).
double sigma_for_gain(const nlohmann::json& rig, double gain_db);

}  // namespace psfcam::daemon
