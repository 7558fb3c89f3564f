// free_run: the camera free-runs and nothing but its own timestamps says when it exposed. The
// camera clock is mapped to the host's on the arrivals of frames at rest (ClockMap upper_bound),
// and the ramp is started on that mapped frame clock, so frames land on the plan up to the map's
// error (the fastest transfer of those frames). The session says the timing is estimated.
#include <algorithm>

#include "sweep_sync_common.hpp"

namespace psfcam::daemon::sync {
namespace {

using Kind = CaptureError::Kind;

class FreeRun final : public SweepSyncBase {
 public:
  using SweepSyncBase::SweepSyncBase;
  Strategy strategy() const override { return Strategy::free_run; }
  void configure(drivers::CameraSettings& cs, const SweepArm&) override {
    cs.trigger = drivers::TriggerMode::free_run;
  }

  SweepTimeline start(const SweepArm& arm) override {
    timing_ = "estimated";
    warn(arm, "timing_estimated",
         "sync free_run: exposure instants are estimated from frame arrivals (a clock map with no edge to "
         "check it); wire the camera's strobe or trigger and choose camera_master, controller_master or "
         "host_trigger for measured timing (docs/hardware.md)");
    // A few frames at rest fit the arrival map; the ramp then starts on the mapped frame clock.
    const auto timeout =
        std::chrono::milliseconds(std::max(3000, static_cast<int>(3000.0 / arm.frame_rate_hz)));
    std::int64_t last_start = 0;
    for (int i = 0; i < 8; ++i) {
      auto f = arm.camera.wait_frame(timeout);
      if (!f)
        throw CaptureError(Kind::device_error, "",
                           arm.camera.name() + ": no frame within " + std::to_string(timeout.count()) +
                               " ms of starting a free-running stream",
                           {{"device", arm.camera.name()}, {"kind", "timeout"}});
      last_start = arrival_estimate(*f);
    }
    const auto period = static_cast<std::int64_t>(1e9 / arm.frame_rate_hz);
    const std::int64_t lead = lead_ns(arm);
    const std::int64_t earliest = drivers::monotonic_ns() + 1'000'000 + lead;
    const std::int64_t k = std::max<std::int64_t>(1, (earliest - last_start + period - 1) / period);
    sleep_until_ns(last_start + k * period - lead);
    const std::int64_t t_cmd = command_ramp(arm);
    timeline_ = timeline_from(arm, t_cmd + lead);
    // How far the command went out from the mapped frame clock (a loaded host is late).
    note_jitter(static_cast<double>(t_cmd - (last_start + k * period - lead)) * 1e-3);
    return timeline_;
  }

  // The map stays as fitted at rest: the ramp was started on it, so every frame is placed on the
  // same clock (a later, faster arrival would shift the estimates against the ramp).
  Placement place(const drivers::Frame& f) override {
    Placement p;
    p.exposure_start_ns = arrivals_.to_host(f.sensor_timestamp_ns);
    p.slot = timeline_.nearest(p.exposure_start_ns);
    return p;
  }
  void finish(SlotVerifier&) override {}
};

}  // namespace

std::unique_ptr<SweepSync> make_free_run(const SyncConfig& cfg) { return std::make_unique<FreeRun>(cfg); }

}  // namespace psfcam::daemon::sync
