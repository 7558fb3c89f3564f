// host_trigger: a dedicated thread fires the camera's triggers at the planned instants (absolute
// clock_nanosleep on CLOCK_MONOTONIC; SCHED_FIFO where the process may use it), either as a
// software trigger command or as a pulse on a trigger io line wired to the camera's trigger input.
// Each trigger's achieved instant is recorded; the difference from the plan is the jitter.
#include <atomic>
#include <thread>

#include "sweep_sync_common.hpp"

namespace psfcam::daemon::sync {
namespace {

using nlohmann::json;
using Kind = CaptureError::Kind;

class HostTrigger final : public SweepSyncBase {
 public:
  explicit HostTrigger(const SyncConfig& cfg) : SweepSyncBase(cfg), matcher_(1) {}
  ~HostTrigger() override { stop_thread(); }
  Strategy strategy() const override { return Strategy::host_trigger; }

  void configure(drivers::CameraSettings& cs, const SweepArm& arm) override {
    via_line_ = cfg_.host_trigger_via == "line";
    if (via_line_ && !arm.trigger)
      throw CaptureError(
          Kind::invalid_params, "rig.sync.host_trigger_via",
          "rig.sync.host_trigger_via: 'line' needs a trigger io device (devices.trigger) with the output '" +
              cfg_.trigger_line + "'");
    cs.trigger = via_line_ ? drivers::TriggerMode::external : drivers::TriggerMode::software;
    cs.trigger_source = via_line_ ? cfg_.camera_trigger_source : "Software";
  }

  SweepTimeline start(const SweepArm& arm) override {
    const std::int64_t t_cmd = command_ramp(arm);
    timeline_ = timeline_from(arm, t_cmd + lead_ns(arm));
    matcher_.reset(timeline_.period_ns);
    const auto latency = static_cast<std::int64_t>(cfg_.trigger_latency_us * 1e3);
    std::vector<std::int64_t> plan;
    for (int i = 0; i < arm.slots; ++i) plan.push_back(timeline_.start(i) - latency);
    stop_ = false;
    thread_ = std::thread([this, &arm, plan] { fire_all(arm, plan); });
    return timeline_;
  }

  Placement place(const drivers::Frame& f) override { return place_on_edge(matcher_, f); }

  std::int64_t last_exposure_ns() const override {
    return timeline_.end() + static_cast<std::int64_t>(cfg_.trigger_latency_us * 1e3) + 20'000'000;
  }

  void finish(SlotVerifier& v) override {
    stop_thread();
    const auto claimed = matcher_.claimed();
    for (std::size_t i = 0; i < claimed.size(); ++i)
      if (!claimed[i] && !v.filled(static_cast<int>(i)) && !v.flagged(static_cast<int>(i)))
        v.flag(static_cast<int>(i),
               "missed trigger: the trigger was fired but the camera exposed no frame for it");
    extra_["clock_map"] = matcher_.map().to_json();
    extra_["triggers_fired"] = claimed.size();
    extra_["trigger"] = via_line_ ? "line " + cfg_.trigger_line + " -> camera " + cfg_.camera_trigger_source
                                  : std::string("software command");
    extra_["realtime"] = realtime_;
  }

 private:
  void fire_all(const SweepArm& arm, const std::vector<std::int64_t>& plan) {
    realtime_ = try_realtime(cfg_.realtime_priority);
    const auto latency = static_cast<std::int64_t>(cfg_.trigger_latency_us * 1e3);
    const auto width = std::chrono::microseconds(static_cast<std::int64_t>(cfg_.pulse_width_us));
    for (const std::int64_t at : plan) {
      if (stop_) return;
      sleep_until_ns(at);
      std::int64_t fired = drivers::monotonic_ns();
      try {
        if (via_line_)
          fired = arm.trigger->pulse(cfg_.trigger_line, width);
        else
          arm.camera.software_trigger();
      } catch (const std::exception&) {
        return;  // the device is gone; the capture meets it through the camera
      }
      jitter_us_.push_back(static_cast<double>(fired - at) * 1e-3);
      matcher_.add_edge(fired + latency);
    }
  }

  void stop_thread() {
    stop_ = true;
    if (thread_.joinable()) thread_.join();
  }

  EdgeMatcher matcher_;
  bool via_line_ = false;
  std::atomic<bool> stop_{false};
  std::thread thread_;
  json realtime_;
};

}  // namespace

std::unique_ptr<SweepSync> make_host_trigger(const SyncConfig& cfg) {
  return std::make_unique<HostTrigger>(cfg);
}

}  // namespace psfcam::daemon::sync
