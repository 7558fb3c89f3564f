// camera_master: the camera free-runs and its exposure-active output (strobe) is wired to a
// trigger io input, whose edges the kernel timestamps on the host clock. A listener thread
// collects the edges from before the first frame; the ramp is started on that edge clock, and
// frames are matched to edges by sequence (the first by time, the rest by their camera-clock
// distance). No edge within the first periods is a wiring error, reported as such.
#include <atomic>
#include <cstdlib>
#include <thread>

#include "sweep_sync_common.hpp"

namespace psfcam::daemon::sync {
namespace {

using Kind = CaptureError::Kind;

class CameraMaster final : public SweepSyncBase {
 public:
  explicit CameraMaster(const SyncConfig& cfg) : SweepSyncBase(cfg), matcher_(1) {}
  ~CameraMaster() override { stop_listener(); }
  Strategy strategy() const override { return Strategy::camera_master; }

  void configure(drivers::CameraSettings& cs, const SweepArm& arm) override {
    bool has_input = false;
    if (arm.trigger)
      for (const auto& l : arm.trigger->lines())
        has_input = has_input || (!l.output && l.name == cfg_.strobe_line);
    if (!has_input)
      throw CaptureError(Kind::invalid_params, "rig.sync.strobe_line",
                         "rig.sync.strobe_line: camera_master needs a trigger io input '" + cfg_.strobe_line +
                             "' wired to the camera's exposure-active output");
    cs.trigger = drivers::TriggerMode::free_run;
    // The listener runs from before the stream starts, so the first exposure's edge is kept.
    period_ns_ = static_cast<std::int64_t>(1e9 / cs.frame_rate_hz);
    matcher_.reset(period_ns_);
    stop_ = false;
    listener_ = std::thread([this, io = arm.trigger] { listen(*io); });
  }

  SweepTimeline start(const SweepArm& arm) override {
    // Edges within a few periods of the stream starting, or the wiring is wrong. A stream's first
    // exposures may still run at the sensor's previous frame duration (a libcamera sensor applies
    // FrameDurationLimits a few frames late): the edges are collected until the last three are
    // at the asked rate, or until the deadline.
    const std::int64_t wait_until = drivers::monotonic_ns() + 4 * period_ns_ + 300'000'000;
    while (!at_asked_rate(matcher_.edge_list()) && drivers::monotonic_ns() < wait_until)
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    if (matcher_.edges() < 3) {
      stop_listener();
      throw CaptureError(
          Kind::device_error, "",
          "sync camera_master: " + std::to_string(matcher_.edges()) + " strobe edge(s) on '" +
              cfg_.strobe_line + "' within " + std::to_string((4 * period_ns_ + 300'000'000) / 1'000'000) +
              " ms of the camera streaming at " + std::to_string(1e9 / static_cast<double>(period_ns_)) +
              " fps: check that the camera's exposure-active output (strobe) is wired to that input and "
              "enabled (docs/hardware.md)",
          {{"device", arm.trigger->name()}, {"kind", "no_strobe"}, {"line", cfg_.strobe_line}});
    }
    // The ramp starts on the strobe clock: slot 0 is exposed at an edge, lead after the command.
    const auto edges = matcher_.edge_list();
    const std::int64_t last = edges.back();
    const std::size_t first = at_asked_rate(edges) ? edges.size() - 3 : 0;  // the settled ones
    const std::int64_t period = (last - edges[first]) / static_cast<std::int64_t>(edges.size() - 1 - first);
    const std::int64_t lead = lead_ns(arm);
    const std::int64_t earliest = drivers::monotonic_ns() + 1'000'000 + lead;
    const std::int64_t k = std::max<std::int64_t>(1, (earliest - last + period - 1) / period);
    const std::int64_t planned = last + k * period - lead;
    std::int64_t t_cmd = 0;
    {
      // A ramp commanded late shifts every exposure off its planned position.
      const RealtimeScope rt(cfg_.realtime_priority);
      sleep_until_ns(planned);
      t_cmd = command_ramp(arm);
      extra_["realtime"] = rt.report();
    }
    note_jitter(static_cast<double>(t_cmd - planned) * 1e-3);
    timeline_ = timeline_from(arm, last + k * period);
    timeline_.period_ns = period;
    extra_["strobe_period_ns"] = period;
    return timeline_;
  }

  Placement place(const drivers::Frame& f) override {
    Placement p;
    const std::int64_t estimate = arrival_estimate(f);
    auto i = matcher_.match(f.sensor_timestamp_ns, estimate);
    if (!i) {  // the listener may not have the edge yet
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      i = matcher_.match(f.sensor_timestamp_ns, estimate);
    }
    p.matched = i.has_value();
    p.exposure_start_ns = i ? matcher_.edge(*i) : estimate;
    p.slot = i ? timeline_.nearest(p.exposure_start_ns) : -1;
    return p;
  }

  void finish(SlotVerifier&) override {
    stop_listener();
    extra_["clock_map"] = matcher_.map().to_json();
    extra_["strobe_edges"] = matcher_.edges();
  }

 private:
  void listen(drivers::TriggerIo& io) {
    const auto strobe_latency = static_cast<std::int64_t>(cfg_.strobe_latency_us * 1e3);
    const std::int64_t since =
        drivers::monotonic_ns();  // edges queued before (an earlier stream) are not ours
    while (!stop_) {
      try {
        auto e = io.wait_edge(cfg_.strobe_line, std::chrono::milliseconds(20));
        if (e && e->rising && e->timestamp_ns >= since) matcher_.add_edge(e->timestamp_ns - strobe_latency);
      } catch (const std::exception&) {
        return;
      }
    }
  }
  // The last three edges are a period apart, to 5 % of the asked frame rate's.
  bool at_asked_rate(const std::vector<std::int64_t>& e) const {
    const std::size_t n = e.size();
    if (n < 3) return false;
    const auto near = [&](std::int64_t d) { return std::abs(d - period_ns_) * 20 <= period_ns_; };
    return near(e[n - 1] - e[n - 2]) && near(e[n - 2] - e[n - 3]);
  }
  void stop_listener() {
    stop_ = true;
    if (listener_.joinable()) listener_.join();
  }

  EdgeMatcher matcher_;
  std::int64_t period_ns_ = 1;
  std::atomic<bool> stop_{false};
  std::thread listener_;
};

}  // namespace

std::unique_ptr<SweepSync> make_camera_master(const SyncConfig& cfg) {
  return std::make_unique<CameraMaster>(cfg);
}

}  // namespace psfcam::daemon::sync
