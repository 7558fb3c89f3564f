// The sweep: arms the camera and actuator, lets the rig's sync strategy start the ramp and time
// the exposures, places every frame in its slot, verifies the slot (window, positions, deviation
// from plan), saves it and streams it into the live in-focus accumulation.
#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <thread>
#include <utility>

#include "capture_run.hpp"
#include "psfcam/daemon/sync/slot_verifier.hpp"
#include "psfcam/daemon/sync/sweep_sync.hpp"
#include "psfcam/pipeline/sweep/streaming.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"
#include "sweep_patterns.hpp"

namespace psfcam::daemon {
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

// Position readback history, to interpolate the actuator position at any instant. Filled by a
// poller thread at a fixed rate during the ramp, so the history does not depend on when frames
// reach the host (a late frame is still placed by the readback around its own exposure).
struct Readback {
  mutable std::mutex m;
  std::deque<drivers::PositionSample> samples;
  void add(const drivers::PositionSample& s) {
    std::lock_guard lk(m);
    // In time order: the poller and a frame's own reading (take_frame) may add out of turn.
    auto at = samples.end();
    if (!samples.empty() && s.host_monotonic_ns < samples.back().host_monotonic_ns)
      at = std::upper_bound(
          samples.begin(), samples.end(), s.host_monotonic_ns,
          [](std::int64_t t, const drivers::PositionSample& x) { return t < x.host_monotonic_ns; });
    samples.insert(at, s);
    if (samples.size() > (1u << 17)) samples.pop_front();
  }
  std::int64_t latest_ns() const {
    std::lock_guard lk(m);
    return samples.empty() ? 0 : samples.back().host_monotonic_ns;
  }
  double at(std::int64_t t_ns) const {
    std::lock_guard lk(m);
    if (samples.empty()) return std::nan("");
    if (samples.size() == 1) return samples.front().position_mm;
    // Bracketing samples (or the first/last two, to extrapolate a little).
    auto it = std::lower_bound(
        samples.begin(), samples.end(), t_ns,
        [](const drivers::PositionSample& s, std::int64_t t) { return s.host_monotonic_ns < t; });
    std::size_t i = static_cast<std::size_t>(std::distance(samples.begin(), it));
    i = std::clamp<std::size_t>(i, 1, samples.size() - 1);
    const auto& a = samples[i - 1];
    const auto& b = samples[i];
    const double dt = static_cast<double>(b.host_monotonic_ns - a.host_monotonic_ns);
    if (dt <= 0) return b.position_mm;
    const double w = static_cast<double>(t_ns - a.host_monotonic_ns) / dt;
    return a.position_mm + std::clamp(w, -1.0, 2.0) * (b.position_mm - a.position_mm);
  }
};

// Polls the actuator every `period` until destroyed, taking every reading since the last poll (one
// for most actuators; each frame's for one that keeps them). A read that fails (device lost)
// ends the polling; the capture loop then meets the loss through the camera or the final checks.
class ReadbackPoller {
 public:
  ReadbackPoller(drivers::FocusActuator& focus, Readback& rb, std::chrono::microseconds period)
      : thread_([this, &focus, &rb, period] {
          std::int64_t last = 0;
          while (!stop_) {
            try {
              for (const auto& s : focus.readings_since(last)) {
                rb.add(s);
                last = std::max(last, s.host_monotonic_ns);
              }
            } catch (const std::exception&) {
              return;
            }
            std::unique_lock lk(m_);
            cv_.wait_for(lk, period, [this] { return stop_.load(); });
          }
        }) {}
  ~ReadbackPoller() {
    stop_ = true;
    cv_.notify_all();
    thread_.join();
  }
  ReadbackPoller(const ReadbackPoller&) = delete;
  ReadbackPoller& operator=(const ReadbackPoller&) = delete;

 private:
  std::atomic<bool> stop_{false};
  std::mutex m_;
  std::condition_variable cv_;
  std::thread thread_;
};

// The sweep's planned exposures for a camera that renders ahead (the simulated one), with the
// actuator also at rest at the run-up start and the run-out end while frames stream.
void hint_plan(drivers::Camera& cam, const SweepInputs& in, double dir) {
  drivers::ExposurePlanHint* hint = cam.plan_hint();
  if (!hint) return;
  const auto& plan = in.plan;
  const double half = 0.5 * in.exposure_us * 1e-6 * plan.actuator_speed_mm_s * dir;
  std::vector<drivers::PlannedExposure> states;
  for (const auto& f : plan.frames)
    states.push_back({f.actuator_mm - half, f.actuator_mm + half, in.exposure_us, in.gain_db,
                      static_cast<std::uint64_t>(f.index)});
  for (const double rest : {plan.actuator_run_up_start_mm, plan.actuator_run_out_end_mm}) {
    if (states.empty()) break;
    drivers::PlannedExposure e = states.front();
    e.focus_start_mm = e.focus_end_mm = rest;
    states.push_back(e);
  }
  hint->prepare(states);
}

// Live path: each frame goes into the in-focus accumulation as it arrives (buffers for the whole
// plan allocated here), so the pipeline after the capture has only the index maps left to do.
std::shared_ptr<pipeline::sweep::StreamingAllInFocus> open_live(Run& run, const drivers::CameraSettings& cs,
                                                                int n) {
  if (!run.req.process || !run.ctx.cfg.run_pipeline_after_capture) return nullptr;
  try {
    // The same parameters as an offline run of the session (live_all_in_focus_params), so both
    // give the same outputs.
    auto live = std::make_shared<pipeline::sweep::StreamingAllInFocus>(
        cv::Size(cs.width, cs.height), n, cs.bit_depth, pipeline::sweep::live_all_in_focus_params());
    // Each push also makes the stabiliser's per-frame half, for the run's own tracking parameters
    // (a prep that does not fit the run is made again there).
    pipeline::sweep::StabiliseParams tracking;
    try {
      tracking = pipeline::sweep::parse_sweep_params(run.ctx.pipeline_params).stabilise;
    } catch (const pipeline::PipelineError&) {
      // the defaults; the run itself reports its parameters' error
    }
    if (tracking.mode != "off") live->prepare_tracking(tracking);
    return live;
  } catch (const std::exception& e) {
    run.warn("live_pipeline_off", std::string("frames are processed after the capture: ") + e.what());
    return nullptr;
  }
}

std::vector<sync::SlotPlan> slot_plan(const SweepInputs& in, const SweepPatterns* patterns) {
  std::vector<sync::SlotPlan> out;
  for (const auto& f : in.plan.frames)
    out.push_back({f.actuator_mm, patterns ? patterns->planned(static_cast<int>(out.size())) : ""});
  return out;
}

// Everything the frame loop works with.
struct SweepState {
  Run& run;
  const SweepInputs& in;
  sync::SweepSync& sync;
  sync::SlotVerifier& verifier;
  Readback& rb;
  sync::SweepTimeline timeline;
  std::shared_ptr<pipeline::sweep::StreamingAllInFocus> live;
  const SweepPatterns* patterns = nullptr;  // a coded sweep's aperture schedule
  std::int64_t exposure_ns = 0;
  std::uint64_t last_id = 0;
  bool have_id = false;
  int unmatched = 0;
  std::int64_t last_arrival_ns = 0;  // host clock when the last frame reached the daemon
  // Per frame: how long it waited queued after its arrival stamp, and how long take_frame took.
  // Of the handling: saving the frame, and pushing it into the live accumulation.
  std::vector<double> queue_lag_ms{}, handling_ms{}, save_ms{}, live_push_ms{};
  std::uint64_t gap_frames = 0;             // frames lost between two delivered ones
  std::uint64_t camera_dropped_before = 0;  // the camera's dropped counter before the stream
};

// Frames lost by the camera (a gap in its sequence) count as dropped where they were exposed
// during the sweep, one frame period apart before this one.
void count_gap(SweepState& st, const drivers::Frame& f, std::int64_t start_ns) {
  if (st.have_id && f.frame_id > st.last_id + 1) {
    st.gap_frames += f.frame_id - st.last_id - 1;
    const std::uint64_t lost =
        lost_frames_in_window(f.frame_id - st.last_id - 1, start_ns, st.timeline.period_ns,
                              st.timeline.start(0), st.timeline.end());
    if (lost > 0) {
      st.run.ctx.counters.dropped += lost;
      st.run.warn("frame_dropped", std::to_string(lost) +
                                       " frame(s) exposed during the sweep lost before sequence " +
                                       std::to_string(f.frame_id));
    }
  }
  if (!st.have_id || f.frame_id > st.last_id) st.last_id = f.frame_id;
  st.have_id = true;
}

sync::Observation observe(const SweepState& st, const drivers::Frame& f, std::int64_t start_ns) {
  sync::Observation o;
  o.exposure_start_ns = start_ns;
  o.exposure_end_ns = start_ns + st.exposure_ns;
  o.position_start_mm = st.rb.at(start_ns);
  o.position_mid_mm = st.rb.at(start_ns + st.exposure_ns / 2);
  o.position_end_mm = st.rb.at(o.exposure_end_ns);
  if (st.patterns) o.pattern = st.patterns->shown(o.exposure_start_ns, o.exposure_end_ns);
  o.sequence = f.frame_id;
  return o;
}

// A frame that reached the host more than two frame periods (and 20 ms) after its exposure ended.
void check_late(SweepState& st, const drivers::Frame& f, int slot, std::int64_t start_ns) {
  const double late_ms = static_cast<double>(f.host_monotonic_ns - (start_ns + st.exposure_ns)) * 1e-6;
  if (late_ms <= 2000.0 / st.in.frame_rate_hz + 20.0) return;
  st.run.ctx.counters.late += 1;
  const std::string why = "late: frame " + std::to_string(f.frame_id) + " arrived " +
                          std::to_string(late_ms) + " ms after its exposure ended";
  st.verifier.flag(slot, why);
  st.run.warn("frame_late", why);
  if (st.run.req.overflow_fail)
    throw CaptureError(Kind::limit_exceeded, "", "overflow policy 'fail': a frame arrived late",
                       {{"limit", "overflow"}});
}

void save_slot(SweepState& st, const drivers::Frame& f, int slot, const sync::Observation& o) {
  json rec{{"slot", slot},
           {"commanded_position_mm", st.in.plan.frames[static_cast<std::size_t>(slot)].actuator_mm},
           {"measured_position_mm", o.position_mid_mm},
           {"exposure_start_ns", o.exposure_start_ns},
           {"aperture_pattern", st.patterns ? json(o.pattern) : json(nullptr)},
           {"diffuser_in", false}};
  const double z = focus_distance_for_actuator(st.run.ctx.cfg, o.position_mid_mm);
  rec["focus_distance_m"] = finite_or_null(z);
  if (!std::isfinite(z)) rec["focus_at_infinity"] = true;
  const std::int64_t t0 = drivers::monotonic_ns();
  st.run.save(f, rec);
  const std::int64_t t1 = drivers::monotonic_ns();
  st.save_ms.push_back(static_cast<double>(t1 - t0) * 1e-6);
  if (st.live) {
    try {
      st.live->push(f.image, slot);
      st.live_push_ms.push_back(static_cast<double>(drivers::monotonic_ns() - t1) * 1e-6);
    } catch (const std::exception& e) {
      st.live.reset();
      st.run.warn("live_pipeline_off", std::string("frames are processed after the capture: ") + e.what());
    }
  }
}

// One frame: false once the sweep is over (every slot filled, or a frame exposed after it).
bool take_frame(SweepState& st, const drivers::Frame& f) {
  const sync::Placement at = st.sync.place(f);
  if (!at.matched) {
    ++st.unmatched;
    return true;
  }
  count_gap(st, f, at.exposure_start_ns);
  const int n = st.verifier.slots();
  if (at.slot < 0) return true;    // the run-up
  if (at.slot >= n) return false;  // exposed after the last slot
  // An actuator whose readback comes with the frames (a libcamera VCM reports its position in
  // each frame's metadata) has this exposure's reading by now, which the poller may not have read.
  // Any other actuator is left to the poller: a read here would be a bus transaction in the frame
  // loop.
  drivers::FocusActuator& focus = *st.run.ctx.rig.focus;
  if (const std::int64_t latest = st.rb.latest_ns();
      focus.readings_come_with_frames() && latest < at.exposure_start_ns + st.exposure_ns / 2) {
    try {
      for (const auto& s : focus.readings_since(latest)) st.rb.add(s);
    } catch (const std::exception&) {  // a lost actuator: the poller has stopped and says so
    }
  }
  const sync::Observation o = observe(st, f, at.exposure_start_ns);
  if (st.verifier.record(at.slot, o) == sync::SlotVerifier::Outcome::duplicate) {
    st.run.ctx.counters.duplicate += 1;
    st.run.warn("frame_duplicate",
                "a second frame for schedule slot " + std::to_string(at.slot) + " was discarded");
    return true;
  }
  st.run.ctx.counters.acquired += 1;
  check_late(st, f, at.slot, at.exposure_start_ns);
  save_slot(st, f, at.slot, o);
  st.run.progress(st.run.saved, n);
  return st.verifier.filled_count() < n;
}

// Frames until the sweep is over, the strategy expects no more, or the camera falls silent.
void frame_loop(SweepState& st, drivers::Camera& cam) {
  const auto timeout = frame_timeout(st.in.exposure_us, st.in.frame_rate_hz);
  const auto grace_ns = static_cast<std::int64_t>(timeout.count()) * 1'000'000;
  std::int64_t last_frame = drivers::monotonic_ns();
  for (;;) {
    st.run.check_cancel();
    auto fr = cam.wait_frame(std::chrono::milliseconds(50));
    const std::int64_t now = drivers::monotonic_ns();
    if (!fr) {
      if (now > st.sync.last_exposure_ns() + grace_ns / 4 && now - last_frame > grace_ns / 4) return;
      if (now - last_frame > grace_ns) {
        st.run.warn("frame_timeout", "no frame within " + std::to_string(timeout.count()) + " ms");
        return;
      }
      continue;
    }
    last_frame = now;
    st.last_arrival_ns = now;
    st.queue_lag_ms.push_back(static_cast<double>(now - fr->host_monotonic_ns) * 1e-6);
    const bool more = take_frame(st, *fr);
    st.handling_ms.push_back(static_cast<double>(drivers::monotonic_ns() - now) * 1e-6);
    if (!more) return;
  }
}

// p50, p99 and max of a per-frame figure (null when there were no frames).
json spread(const std::vector<double>& x) {
  return {{"p50", finite_or_null(sync::percentile_abs(x, 50))},
          {"p99", finite_or_null(sync::percentile_abs(x, 99))},
          {"max", finite_or_null(sync::percentile_abs(x, 100))}};
}

// Frames the camera dropped after the last one it delivered leave no gap in the sequence: its
// own counter says how many. As many of the slots left empty at the end of the plan are flagged
// dropped and counted (a camera out of buffers drops the frames a slow consumer has not taken).
// When the camera lost at least as many frames as slots are empty, every empty slot is one of
// them (the gaps were counted as they came), not a missed trigger.
void count_camera_drops(SweepState& st, const drivers::Camera& cam) {
  const std::uint64_t lost = cam.counters().dropped - st.camera_dropped_before;
  std::uint64_t trailing = lost > st.gap_frames ? lost - st.gap_frames : 0, flagged = 0;
  for (int slot = st.verifier.slots() - 1; slot >= 0 && trailing > 0 && !st.verifier.filled(slot);
       --slot, --trailing) {
    st.verifier.flag(slot, "dropped: the camera lost this slot's frame after the last one it delivered");
    ++flagged;
  }
  if (flagged > 0) {
    st.run.ctx.counters.dropped += flagged;
    st.run.warn("frame_dropped",
                std::to_string(flagged) + " frame(s) at the end of the sweep dropped by the camera");
  }
  const int empty = st.verifier.slots() - st.verifier.filled_count();
  if (lost == 0 || lost < static_cast<std::uint64_t>(empty)) return;
  for (int slot = 0; slot < st.verifier.slots(); ++slot)
    if (!st.verifier.filled(slot) && !st.verifier.flagged(slot))
      st.verifier.flag(slot, "dropped: the camera lost this slot's frame (a gap in its frame ids)");
}

// Stops the strategy, verifies every slot and applies the overflow policy; the session is
// incomplete (drop) or the run fails (fail) when a slot did not pass.
json finish_sweep(SweepState& st, sync::SweepSync& strategy, SweepPatterns* patterns) {
  Run& run = st.run;
  strategy.finish(st.verifier);
  if (patterns) {
    patterns->stop();
    run.meta_extra["aperture_schedule"] = patterns->report();
  }
  const int n = st.verifier.slots(), missing = st.verifier.missing(), failed = st.verifier.failed();
  run.ctx.counters.missing = static_cast<std::uint64_t>(missing);
  std::vector<double> dev = st.verifier.deviations();
  json report = strategy.report();
  report["deviation_steps"] = {{"p50", finite_or_null(sync::percentile_abs(dev, 50))},
                               {"p99", finite_or_null(sync::percentile_abs(dev, 99))},
                               {"max", finite_or_null(sync::percentile_abs(dev, 100))}};
  report["unmatched_frames"] = st.unmatched;
  run.meta_extra["sync"] = report;
  run.meta_extra["slots"] = st.verifier.to_json();
  if (missing > 0)
    run.warn("frames_missing",
             std::to_string(missing) + " of " + std::to_string(n) + " scheduled frames were not captured");
  if (failed > 0) {
    run.incomplete_reason = st.verifier.summary();
    run.warn("slots_failed", run.incomplete_reason);
    if (run.req.overflow_fail)
      throw CaptureError(Kind::limit_exceeded, "", "overflow policy 'fail': " + run.incomplete_reason,
                         {{"limit", "overflow"}, {"slots_failed", failed}});
  }
  // The weights' coarse tier, where the stack needs it, runs in the pipeline, once stabilisation has
  // shown that the frames stay as they were pushed (run_sweep_session).
  if (st.live && st.live->complete()) run.ctx.streamed = st.live;
  std::sort(dev.begin(), dev.end());
  return {{"frames_expected", n},
          {"frames_saved", run.saved},
          {"missing", missing},
          {"slots_failed", failed},
          {"sync", sync::to_string(strategy.strategy())},
          {"streamed_to_pipeline", st.live ? st.live->pushed() : 0},
          {"last_frame_monotonic_ns", st.last_arrival_ns},
          {"frames_handled", st.handling_ms.size()},
          {"frame_handling_ms", spread(st.handling_ms)},
          {"queue_lag_ms", spread(st.queue_lag_ms)},
          {"frame_timing_ms",
           {{"handling", st.handling_ms},
            {"queue_lag", st.queue_lag_ms},
            {"save", st.save_ms},
            {"live_push", st.live_push_ms}}},
          {"schedule_phase_steps", dev.empty() ? json(nullptr) : json(dev[dev.size() / 2])}};
}

}  // namespace

json run_sweep_capture(Run& run, const SweepInputs& in) {
  CaptureContext& ctx = run.ctx;
  drivers::Camera& cam = *ctx.rig.camera;
  drivers::FocusActuator& focus = *ctx.rig.focus;
  const auto& plan = in.plan;
  const int n = plan.frame_count;
  const double dir = plan.actuator_end_mm >= plan.actuator_start_mm ? 1.0 : -1.0;
  const double step_act = n > 1 ? std::abs(plan.actuator_end_mm - plan.actuator_start_mm) / (n - 1)
                                : plan.step_mm / std::max(1e-12, in.mm_per_unit);
  ctx.counters.expected = static_cast<std::uint64_t>(n);
  const sync::SyncConfig sc = sync_config(run.req, ctx.cfg);
  auto strategy = sync::make_sweep_sync(sc);
  sync::SweepArm arm{cam,
                     focus,
                     ctx.rig.trigger.get(),
                     n,
                     in.frame_rate_hz,
                     in.exposure_us,
                     plan.run_up_s,
                     plan.actuator_run_out_end_mm,
                     plan.actuator_speed_mm_s,
                     {},
                     [&run](const std::string& c, const std::string& m) { run.warn(c, m); }};
  const double half = 0.5 * in.exposure_us * 1e-6 * plan.actuator_speed_mm_s * dir;
  for (const auto& f : plan.frames) arm.exposure_start_mm.push_back(f.actuator_mm - half);

  ctx.progress(0.0, "preparing");
  hint_plan(cam, in, dir);
  drivers::CameraSettings cs = cam.settings();
  cs.frame_rate_hz = in.frame_rate_hz;
  cs.exposure_us = in.exposure_us;
  cs.gain_db = in.gain_db;
  strategy->configure(cs, arm);
  cam.configure(cs);
  focus.move_to(plan.actuator_run_up_start_mm, focus.limits().max_speed_mm_s);
  focus.wait_idle(std::chrono::milliseconds(
      static_cast<int>(5000 + 2000.0 * std::abs(focus.limits().max_mm - focus.limits().min_mm) /
                                  focus.limits().max_speed_mm_s)));
  run.check_cancel();
  // A coded sweep's first pattern is shown and settled before the ramp starts.
  const std::unique_ptr<SweepPatterns> patterns = SweepPatterns::open(run, in, sc);
  // The live path's buffers (the sums, the frames, the stabiliser's) before the camera streams:
  // setting them up faults in their pages (tens of ms), which would otherwise queue frames.
  auto live = open_live(run, cs, n);
  const std::uint64_t dropped_before = cam.counters().dropped;
  cam.start(static_cast<std::size_t>(n) + 16);
  ctx.state.transition(State::capturing, "sweep of " + std::to_string(n) + " frames (sync " +
                                             sync::to_string(sc.strategy) + ")");
  sync::SlotVerifier verifier(slot_plan(in, patterns.get()), step_act, sc.tolerance_steps);
  Readback rb;
  rb.add(focus.position());
  // Eight readings per frame step, between 0.5 and 5 ms apart.
  ReadbackPoller poller(focus, rb,
                        std::chrono::microseconds(static_cast<std::int64_t>(
                            std::clamp(1e6 / in.frame_rate_hz / 8.0, 500.0, 5000.0))));
  SweepState st{run, in, *strategy, verifier, rb, {}, std::move(live)};
  st.camera_dropped_before = dropped_before;
  for (auto* v : {&st.queue_lag_ms, &st.handling_ms, &st.save_ms, &st.live_push_ms})
    v->reserve(static_cast<std::size_t>(n) + 16);  // no allocation in the frame loop
  st.exposure_ns = static_cast<std::int64_t>(in.exposure_us * 1e3);
  st.patterns = patterns.get();
  try {
    st.timeline = strategy->start(arm);
    if (patterns) patterns->start(st.timeline);
    frame_loop(st, cam);
  } catch (...) {
    strategy->finish(verifier);
    run.meta_extra["sync"] = strategy->report();
    run.meta_extra["slots"] = verifier.to_json();
    if (patterns) {
      patterns->stop();
      run.meta_extra["aperture_schedule"] = patterns->report();
    }
    throw;
  }
  cam.stop();
  focus.stop();
  count_camera_drops(st, cam);
  return finish_sweep(st, *strategy, patterns.get());
}

}  // namespace psfcam::daemon
