#pragma once
// The capture sequencer: turns a capture request into a per-frame schedule (capture.plan), and
// runs it on the rig (capture.start): arms the devices, lets the leader (camera frame clock, or the
// software trigger for the pair modes) step the followers, tags every frame and checks it against
// the schedule (missing, duplicate, late), applies the overflow policy, and streams frames to the
// session store.

#include <nlohmann/json.hpp>

#include <limits>
#include <opencv2/core.hpp>

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/events.hpp"
#include "psfcam/daemon/session_store.hpp"
#include "psfcam/daemon/state_machine.hpp"
#include "psfcam/drivers/factory.hpp"

namespace psfcam::pipeline::sweep {
class StreamingAllInFocus;
}

namespace psfcam::daemon {

// A validated capture request (capture.plan / capture.start params).
struct CaptureRequest {
  std::string mode;
  nlohmann::json params = nlohmann::json::object();  // validated against capture_modes[mode], defaults applied
  bool overflow_fail = false;
  bool process = true;
};

// Validates params["params"] against the mode schema (RpcError(invalid_params) naming params.params.<key>).
CaptureRequest parse_capture_request(const nlohmann::json& params);

// The schedule and every limit it would break: {mode, feasible, violations, suggestions,
// estimated_time_s, frame_count, frames, derived}. Pure: touches no device.
nlohmann::json plan_capture(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                            double free_disk_mb);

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
  std::shared_ptr<const pipeline::sweep::StreamingAllInFocus> streamed;
};

// Runs the capture; returns {session, counters, frames, status}. Throws RpcError on failure
// (device_error for a lost device, limit_exceeded for disk or overflow, cancelled on abort); the
// session, if created, is always finished (complete / incomplete / failed) before it returns.
nlohmann::json run_capture(const CaptureRequest& req, CaptureContext& ctx);

nlohmann::json pattern_to_json(const cv::Mat& pattern);

// Places sweep frames in schedule slots from their measured position along the sweep (mm from the
// first slot's position, in the sweep's direction). A free-running camera's frames fall at an
// arbitrary but fixed phase to the schedule, one frame per step at the planned speed: rounding
// each position to the nearest slot would make frames half a step off jitter between two slots (a
// duplicate and a gap). The phase of the first frame inside the sweep is taken as the schedule's
// offset instead; each frame keeps its measured position, so the offset costs no accuracy.
class SweepSlots {
 public:
  SweepSlots(int slots, double step_mm) : slots_(slots), step_(step_mm) {}
  enum class Where { run_up, slot, done };
  struct Placement {
    Where where = Where::run_up;
    int slot = -1;
  };
  Placement place(double along_mm);
  // The offset of the frames from the schedule in steps (−0.5..0.75); NaN before the first frame.
  double phase_steps() const { return phase_ / step_; }

 private:
  int slots_;
  double step_;
  double phase_ = std::numeric_limits<double>::quiet_NaN();
};

// Of `gap` frames lost just before a frame exposed (mid-exposure) at `mid_ns`, one frame period
// apart, how many were exposed in [window_begin_ns, window_end_ns] (the ramp): the camera
// free-runs from its start, and frames lost while the stage is still at rest fill no slot.
std::uint64_t lost_frames_in_window(std::uint64_t gap, std::int64_t mid_ns, std::int64_t period_ns,
                                    std::int64_t window_begin_ns, std::int64_t window_end_ns);

// Noise σ (0..1 image range) at a gain from the rig's sensor.noise_calibration (log-linear).
double sigma_for_gain(const nlohmann::json& rig, double gain_db);

}  // namespace psfcam::daemon
