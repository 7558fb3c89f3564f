// The pair modes (coded_pair, coded_single, diffusion_pair): one exposure per aperture pattern or
// diffuser state, each triggered by the host only once its pattern is committed and settled (the
// modulator's stable instant plus the rig's sync.pattern_settle_ms), then checked slot by slot.
// A camera without a software trigger (a libcamera sensor) streams instead: each exposure is the
// first frame that, placed on the host clock by the frame arrivals, started at least a frame period
// after its pattern or diffuser was ready.
#include <algorithm>
#include <cmath>
#include <limits>
#include <optional>

#include "capture_run.hpp"
#include "psfcam/daemon/sync/clock_map.hpp"
#include "psfcam/daemon/sync/pattern_log.hpp"
#include "psfcam/daemon/sync/slot_verifier.hpp"
#include "sync/sweep_sync_common.hpp"

namespace psfcam::daemon {
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// Uploads the mode's patterns to slots 0.. and records them in meta.json; returns their labels.
std::vector<std::string> upload_patterns(Run& run) {
  CaptureContext& ctx = run.ctx;
  const json& p = run.req.params;
  const bool single = run.req.mode == "coded_single";
  if (!ctx.rig.aperture)
    throw CaptureError(Kind::invalid_state, "mode", "this rig has no aperture modulator");
  std::vector<std::pair<std::string, std::string>> specs;
  if (single) {
    const std::string given = p.value("pattern", "auto");
    specs.emplace_back(
        "A", given == "auto"
                 ? bank_pattern_for_sigma(ctx.cfg, sigma_for_gain(ctx.cfg.rig, p.value("gain_db", 0.0)))
                 : given);
  } else {
    specs.emplace_back("A", pair_pattern_spec(run.req, ctx.cfg, false));
    specs.emplace_back("B", pair_pattern_spec(run.req, ctx.cfg, true));
    if (p.value("pattern_a", "auto") == "auto" && specs[0].second == "circular")
      run.warn("pattern_fallback",
               "the aperture bank has no optimised pair (index.json \"pairs\"); using a circular "
               "pair (ratio 1.5)");
  }
  json apertures = json::object();
  std::vector<std::string> labels;
  for (std::size_t i = 0; i < specs.size(); ++i) {
    const std::string field =
        single ? "params.params.pattern" : (i == 0 ? "params.params.pattern_a" : "params.params.pattern_b");
    cv::Mat pat = resolve_pattern(specs[i].second, ctx.cfg, field);
    if (pat.empty()) pat = resolve_pattern("circular", ctx.cfg, field);  // "open" still needs a slot
    ctx.rig.aperture->upload(static_cast<int>(i), pat);
    apertures[specs[i].first] = {{"id", specs[i].second}, {"slot", i}, {"pattern", pattern_to_json(pat)}};
    labels.push_back(specs[i].first);
  }
  run.session->meta()["apertures"] = apertures;
  return labels;
}

// Shows slot i and waits until the modulator reports it stable plus the rig's settle time (an
// absolute sleep); returns that instant.
std::int64_t show_pattern(Run& run, int slot, double settle_ms, const std::string& label,
                          sync::PatternLog& log) {
  const std::int64_t ready = commit_pattern(*run.ctx.rig.aperture, slot, slot, label, settle_ms, log);
  sync::sleep_until_ns(ready);
  return ready;
}

// The diffuser in or out for exposure i of diffusion_pair (motorised, or the user moves it).
void place_diffuser(Run& run, bool want_in) {
  CaptureContext& ctx = run.ctx;
  drivers::Diffuser& d = *ctx.rig.diffuser;
  const double settle = run.req.params.value("settle_timeout_ms", 10000.0);
  if (d.info().motorised) {
    d.set_inserted(want_in);
    d.wait_settled(std::chrono::milliseconds(static_cast<int>(settle)));
  } else if (d.inserted() != want_in) {
    ctx.state.transition(State::waiting_for_user, want_in ? "place the diffuser" : "remove the diffuser");
    const bool go =
        ctx.wait_for_user(want_in ? "place the diffuser in front of the scene, then call capture.continue"
                                  : "remove the diffuser, then call capture.continue");
    if (!go) throw CaptureError(Kind::cancelled, "", "capture aborted while waiting for the user");
    d.confirm_manual(want_in);
    ctx.state.transition(State::capturing, "resumed");
  }
}

bool has_software_trigger(const drivers::Camera& cam) {
  const json caps = cam.describe().value("capabilities", json::array());
  return std::find(caps.begin(), caps.end(), "software_trigger") != caps.end();
}

// Returns the frame rate the camera runs at.
double start_camera(Run& run, double exposure, double gain, bool triggered) {
  drivers::Camera& cam = *run.ctx.rig.camera;
  drivers::CameraSettings cs = cam.settings();
  cs.exposure_us = exposure;
  cs.gain_db = gain;
  cs.trigger = triggered ? drivers::TriggerMode::software : drivers::TriggerMode::free_run;
  cs.trigger_source = triggered ? "Software" : "";
  cs.frame_rate_hz =
      std::min(cs.frame_rate_hz, std::min(cam.limits().max_frame_rate_hz, 1e6 / (exposure + 1000.0)));
  cam.configure(cs);
  cam.start(triggered ? 4 : 64);  // a streaming camera's frames queue while a pattern switches
  return cs.frame_rate_hz;
}

// The exposures of a streaming camera: frames are placed on the host clock by the lower envelope
// of their arrivals (sync::ClockMap::upper_bound), which errs late by the fastest transfer; a
// streaming camera keeps that under a frame period, so a frame placed a period or more after the
// ready instant started after it.
class StreamedExposures {
 public:
  StreamedExposures(drivers::Camera& cam, double frame_rate_hz)
      : cam_(cam),
        period_ns_(static_cast<std::int64_t>(1e9 / frame_rate_hz)),
        arrivals_(sync::ClockMap::Kind::upper_bound) {}

  sync::Observation take(std::int64_t ready_ns, const sync::PatternLog* log, drivers::Frame& out,
                         std::chrono::milliseconds timeout) {
    const std::int64_t deadline = ready_ns + static_cast<std::int64_t>(timeout.count()) * 1'000'000;
    while (drivers::monotonic_ns() < deadline) {
      auto f = cam_.wait_frame(std::chrono::milliseconds(50));
      if (!f) continue;
      const auto exposure_ns = static_cast<std::int64_t>(f->exposure_us * 1e3);
      arrivals_.add(f->sensor_timestamp_ns + exposure_ns, f->host_monotonic_ns);
      const std::int64_t start = arrivals_.to_host(f->sensor_timestamp_ns);
      if (start < ready_ns + period_ns_) {
        ++skipped_;
        continue;
      }
      sync::Observation obs;
      obs.position_start_mm = obs.position_mid_mm = obs.position_end_mm = kNaN;
      obs.exposure_start_ns = start;
      obs.exposure_end_ns = start + exposure_ns;
      obs.pattern = log ? log->during(obs.exposure_start_ns, obs.exposure_end_ns) : "";
      obs.sequence = f->frame_id;
      out = std::move(*f);
      return obs;
    }
    throw CaptureError(Kind::device_error, "",
                       cam_.name() + ": no frame within " + std::to_string(timeout.count()) +
                           " ms of the pattern being ready",
                       {{"device", cam_.name()}, {"kind", "timeout"}});
  }

  json report(const sync::SyncConfig& sc) const {
    return {{"strategy", "free_run"},
            {"trigger",
             "none: the camera streams and each exposure is the first frame placed a period after "
             "its pattern was ready"},
            {"timing", "estimated"},
            {"frames_skipped", skipped_},
            {"arrival_clock_map", arrivals_.to_json()},
            {"config", sc.to_json()}};
  }

 private:
  drivers::Camera& cam_;
  std::int64_t period_ns_;
  sync::ClockMap arrivals_;
  int skipped_ = 0;
};

// One exposure: trigger, wait for the frame, and what the verifier needs to know about it.
sync::Observation expose(Run& run, const std::string& shown, double latency_us, drivers::Frame& out,
                         std::chrono::milliseconds timeout) {
  CaptureContext& ctx = run.ctx;
  sync::Observation obs;
  obs.position_start_mm = obs.position_mid_mm = obs.position_end_mm = kNaN;
  if (ctx.rig.focus)
    obs.position_start_mm = obs.position_mid_mm = obs.position_end_mm = ctx.rig.focus->position().position_mm;
  const std::int64_t fired = drivers::monotonic_ns();
  ctx.rig.camera->software_trigger();
  out = wait_one(*ctx.rig.camera, timeout);
  obs.exposure_start_ns = fired + static_cast<std::int64_t>(latency_us * 1e3);
  obs.exposure_end_ns = obs.exposure_start_ns + static_cast<std::int64_t>(out.exposure_us * 1e3);
  obs.pattern = shown;
  obs.sequence = out.frame_id;
  return obs;
}

}  // namespace

json run_pair_capture(Run& run) {
  CaptureContext& ctx = run.ctx;
  const json& p = run.req.params;
  const double exposure = p.value("exposure_us", 20000.0), gain = p.value("gain_db", 0.0);
  const bool diffusion = run.req.mode == "diffusion_pair";
  const int n = run.req.mode == "coded_single" ? 1 : 2;
  const sync::SyncConfig sc = sync_config(run.req, ctx.cfg);
  ctx.counters.expected = static_cast<std::uint64_t>(n);
  const std::vector<std::string> labels = diffusion ? std::vector<std::string>{} : upload_patterns(run);
  std::vector<sync::SlotPlan> plan;
  for (int i = 0; i < n; ++i) plan.push_back({kNaN, diffusion ? "" : labels[static_cast<std::size_t>(i)]});
  sync::SlotVerifier verifier(plan, 0.0, sc.tolerance_steps);
  if (p.contains("focus_mm") && ctx.rig.focus) {
    ctx.rig.focus->move_to(p["focus_mm"].get<double>(), ctx.rig.focus->limits().max_speed_mm_s);
    ctx.rig.focus->wait_idle(std::chrono::seconds(30));
  }
  const bool triggered = has_software_trigger(*ctx.rig.camera);
  const double rate = start_camera(run, exposure, gain, triggered);
  std::optional<StreamedExposures> streamed;
  if (!triggered) {
    streamed.emplace(*ctx.rig.camera, rate);
    run.warn("timing_estimated",
             ctx.rig.camera->name() +
                 " has no software trigger: each exposure is the first streamed frame that "
                 "started a frame period after its pattern was ready, placed by its arrival");
  }
  sync::PatternLog log;
  ctx.state.transition(State::capturing, run.req.mode);
  for (int i = 0; i < n; ++i) {
    run.check_cancel();
    json rec{{"aperture_pattern", nullptr},
             {"diffuser_in", false},
             {"commanded_position_mm", nullptr},
             {"measured_position_mm", nullptr}};
    std::string shown;
    std::int64_t ready = 0;
    if (diffusion) {
      place_diffuser(run, i == 1);
      rec["diffuser_in"] = i == 1;
      ready = drivers::monotonic_ns();
    } else {
      ready = show_pattern(run, i, sc.pattern_settle_ms, labels[static_cast<std::size_t>(i)], log);
      rec["pattern_ready_ns"] = ready;
      // What the modulator shows when the trigger goes out (checked against the slot's plan).
      const int sel = ctx.rig.aperture->selected();
      shown =
          sel >= 0 && sel < static_cast<int>(labels.size()) ? labels[static_cast<std::size_t>(sel)] : "none";
      rec["aperture_pattern"] = shown;
    }
    drivers::Frame f;
    const sync::Observation obs =
        streamed ? streamed->take(ready, diffusion ? nullptr : &log, f, frame_timeout(exposure, rate))
                 : expose(run, shown, sc.trigger_latency_us, f, frame_timeout(exposure, 1.0));
    if (streamed && !diffusion) rec["aperture_pattern"] = obs.pattern;
    if (std::isfinite(obs.position_mid_mm)) {
      rec["measured_position_mm"] = obs.position_mid_mm;
      rec["focus_distance_m"] = finite_or_null(focus_distance_for_actuator(ctx.cfg, obs.position_mid_mm));
    }
    rec["exposure_start_ns"] = obs.exposure_start_ns;
    verifier.record(i, obs);
    ctx.counters.acquired += 1;
    run.save(f, rec);
    run.progress(i + 1, n);
  }
  ctx.rig.camera->stop();
  if (diffusion && ctx.rig.diffuser->info().motorised) ctx.rig.diffuser->set_inserted(false);
  run.meta_extra["sync"] = streamed ? streamed->report(sc)
                                    : json{{"strategy", "host_trigger"},
                                           {"trigger", "software command"},
                                           {"timing", "measured"},
                                           {"config", sc.to_json()}};
  run.meta_extra["slots"] = verifier.to_json();
  if (!verifier.complete()) run.incomplete_reason = verifier.summary();
  return {{"frames_expected", n}, {"frames_saved", run.saved}, {"missing", verifier.missing()}};
}

}  // namespace psfcam::daemon
