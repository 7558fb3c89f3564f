// controller_master: the rig controller reads the actuator's encoder and pulses the camera's
// trigger input as the actuator crosses each slot's exposure-start position, with the host out of
// the loop; the camera runs in external-trigger mode. The daemon arms both, starts the ramp, and
// matches one frame to each pulse the controller reports.
#include "sweep_sync_common.hpp"

namespace psfcam::daemon::sync {
namespace {

using Kind = CaptureError::Kind;

class ControllerMaster final : public SweepSyncBase {
 public:
  explicit ControllerMaster(const SyncConfig& cfg) : SweepSyncBase(cfg), matcher_(1) {}
  ~ControllerMaster() override {
    if (trigger_) trigger_->disarm_pulses();
  }
  Strategy strategy() const override { return Strategy::controller_master; }

  void configure(drivers::CameraSettings& cs, const SweepArm& arm) override {
    if (!arm.trigger || !arm.trigger->can_pulse_at_positions())
      throw CaptureError(
          Kind::invalid_params, "rig.sync.strategy",
          "rig.sync.strategy: controller_master needs a rig controller that pulses at actuator positions "
          "(devices.trigger" +
              std::string(arm.trigger ? " '" + arm.trigger->backend() + "' cannot" : " is absent") +
              "); use host_trigger or camera_master");
    cs.trigger = drivers::TriggerMode::external;
    cs.trigger_source = cfg_.camera_trigger_source;
  }

  SweepTimeline start(const SweepArm& arm) override {
    trigger_ = arm.trigger;
    trigger_->arm_position_pulses(cfg_.trigger_line, arm.exposure_start_mm,
                                  std::chrono::microseconds(static_cast<std::int64_t>(cfg_.pulse_width_us)));
    const std::int64_t t_cmd = command_ramp(arm);
    timeline_ = timeline_from(arm, t_cmd + lead_ns(arm));
    matcher_.reset(timeline_.period_ns);
    return timeline_;
  }

  Placement place(const drivers::Frame& f) override {
    refresh_edges();
    return place_on_edge(matcher_, f);
  }

  // The pulses follow the actuator, not the clock: allow a lagging stage a second more.
  std::int64_t last_exposure_ns() const override { return timeline_.end() + 1'000'000'000; }

  void finish(SlotVerifier& v) override {
    refresh_edges();
    const auto pulses = matcher_.edges();
    if (trigger_) trigger_->disarm_pulses();
    const auto claimed = matcher_.claimed();
    for (std::size_t i = 0; i < claimed.size(); ++i)
      if (!claimed[i] && !v.filled(static_cast<int>(i)) && !v.flagged(static_cast<int>(i)))
        v.flag(static_cast<int>(i),
               "missed trigger: the controller pulsed but the camera exposed no frame for it");
    for (std::size_t i = pulses; i < static_cast<std::size_t>(v.slots()); ++i)
      v.flag(static_cast<int>(i),
             "no pulse: the controller did not see the actuator cross this slot's position");
    // The pulses' timing against the plan's clock shows how far the stage was from its planned motion.
    const auto edges = matcher_.edge_list();
    std::vector<double> off;
    for (std::size_t i = 0; i < edges.size(); ++i)
      off.push_back(static_cast<double>(edges[i] - timeline_.start(static_cast<int>(i))) * 1e-3);
    extra_["pulse_offset_from_clock_us"] = {{"p50", percentile_abs(off, 50)},
                                            {"max", percentile_abs(off, 100)}};
    extra_["clock_map"] = matcher_.map().to_json();
    extra_["pulses"] = pulses;
    extra_["trigger"] = "controller line " + cfg_.trigger_line + " -> camera " + cfg_.camera_trigger_source;
  }

 private:
  // The controller's pulses so far, shifted by the trigger-to-exposure latency.
  void refresh_edges() {
    if (!trigger_) return;
    auto pulses = trigger_->emitted_pulses();
    const auto latency = static_cast<std::int64_t>(cfg_.trigger_latency_us * 1e3);
    for (auto& t : pulses) t += latency;
    if (pulses.size() != matcher_.edges()) matcher_.set_edges(std::move(pulses));
  }

  drivers::TriggerIo* trigger_ = nullptr;
  EdgeMatcher matcher_;
};

}  // namespace

std::unique_ptr<SweepSync> make_controller_master(const SyncConfig& cfg) {
  return std::make_unique<ControllerMaster>(cfg);
}

}  // namespace psfcam::daemon::sync
