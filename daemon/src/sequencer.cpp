#include "psfcam/daemon/sequencer.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <deque>
#include <fstream>
#include <future>
#include <limits>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "capture_run.hpp"
#include "psfcam/daemon/pattern_files.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/optics/sweep_plan.hpp"
#include "psfcam/optics/thin_lens.hpp"
#include "psfcam/pipeline/coded/aperture_jobs.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/streaming.hpp"
#include "psfcam/proto/protocol.hpp"
#include "psfcam/proto/schema.hpp"
#include "sweep_patterns.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

// A device's failure during a capture. data.field is the driver's own name for the setting, and is
// there (empty) when the driver named none.
CaptureError device_error(const drivers::DeviceError& e) {
  return CaptureError(
      e.kind() == drivers::ErrorKind::invalid_setting ? Kind::invalid_params : Kind::device_error, e.field(),
      e.device() + ": " + e.what(),
      {{"device", e.device()}, {"kind", drivers::to_string(e.kind())}, {"field", e.field()}});
}

}  // namespace

json finite_or_null(double x) { return std::isfinite(x) ? json(x) : json(nullptr); }

json pattern_to_json(const cv::Mat& p) {
  json rows = json::array();
  for (int y = 0; y < p.rows; ++y) {
    json row = json::array();
    for (int x = 0; x < p.cols; ++x) row.push_back(std::round(p.at<float>(y, x) * 1e4) / 1e4);
    rows.push_back(row);
  }
  return rows;
}

double sigma_for_gain(const json& rig, double gain_db) {
  const json cal = rig.value("sensor", json::object()).value("noise_calibration", json::array());
  if (cal.empty()) return 0.005;  // the thesis's design noise level (ch. 4)
  try {
    return pipeline::sigma_from_gain(cal, gain_db);
  } catch (const pipeline::PipelineError& e) {
    throw CaptureError(Kind::invalid_params, "rig.sensor.noise_calibration",
                       std::string("rig sensor.noise_calibration: ") + e.what());
  }
}

// Bank pattern for a noise level (§3.4.2): the one optimised for the nearest σ (log scale).
// Falls back to the circular aperture when the bank is empty, and says so in the plan.
std::string bank_pattern_for_sigma(const config::DaemonConfig& cfg, double sigma) {
  try {
    return pipeline::select_bank_pattern(sigma, aperture_bank(cfg)).string();
  } catch (const pipeline::PipelineError&) {
    return "circular";
  }
}

namespace {

// ---- planning ----------------------------------------------------------------------------------

struct Violations {
  json list = json::array();
  json suggestions = json::array();
  void add(const std::string& limit, const std::string& message) {
    list.push_back({{"limit", limit}, {"message", message}});
  }
};

double frame_bytes(const config::DaemonConfig& cfg) {
  const auto& o = cfg.rig["optics"];
  return static_cast<double>(o["width"].get<int>()) * o["height"].get<int>() * 2.0;
}

// A count as text: an integer while it is one, otherwise (a count far beyond any integer type) %.4g.
std::string count_text(double n) {
  if (n < 1e15) return std::to_string(static_cast<long long>(n));
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.4g", n);
  return buf;
}

void check_common(const config::DaemonConfig& cfg, double frames, double free_disk_mb, Violations& v) {
  if (frames > cfg.limits.max_frames_per_stack)
    v.add("max_frames_per_stack", count_text(frames) + " frames exceed the limit of " +
                                      std::to_string(cfg.limits.max_frames_per_stack));
  const double need_mb = frames * frame_bytes(cfg) / (1024.0 * 1024.0) * 1.05 + 1.0;
  if (free_disk_mb - need_mb < cfg.limits.min_free_disk_mb)
    v.add("min_free_disk_mb",
          "the capture needs " + count_text(need_mb) + " MiB and would leave " +
              (need_mb < 1e15 ? std::to_string(static_cast<long long>(free_disk_mb - need_mb)) : "nothing") +
              " MiB free (minimum " + std::to_string(static_cast<int>(cfg.limits.min_free_disk_mb)) +
              " MiB)");
}

// The frame count of the sweep, in closed form, checked against max_frames_per_stack before any
// frame is laid out: past the limit the request is refused with every limit the count breaks.
void check_sweep_size(const optics::SweepRequest& r, const config::DaemonConfig& cfg, double free_disk_mb,
                      Violations& v) {
  double count = 0;
  try {
    count = optics::sweep_frame_count(r);
  } catch (const std::invalid_argument& e) {
    throw CaptureError(Kind::invalid_params, "params", std::string("params: ") + e.what());
  }
  if (count <= cfg.limits.max_frames_per_stack) return;
  check_common(cfg, count, free_disk_mb, v);
  throw CaptureError(Kind::limit_exceeded, "params.params",
                     "max_frames_per_stack: the sweep needs " + count_text(count) + " frames, the limit is " +
                         std::to_string(cfg.limits.max_frames_per_stack) +
                         " (raise coc_px or narrow the depth range)",
                     {{"limit", "max_frames_per_stack"},
                      {"frame_count", count},
                      {"value", cfg.limits.max_frames_per_stack},
                      {"violations", v.list}});
}

void check_exposure(const drivers::Rig& rig, double exposure_us, double gain_db, Violations& v) {
  const auto lim = rig.camera->limits();
  if (exposure_us < lim.min_exposure_us || exposure_us > lim.max_exposure_us)
    v.add("exposure_us", "exposure " + std::to_string(exposure_us) + " us is outside the camera's [" +
                             std::to_string(lim.min_exposure_us) + ", " +
                             std::to_string(lim.max_exposure_us) + "] us");
  if (gain_db > lim.max_gain_db)
    v.add("gain_db", "gain " + std::to_string(gain_db) + " dB exceeds the camera's " +
                         std::to_string(lim.max_gain_db) + " dB");
}

struct SweepSetup {
  optics::SweepPlan plan;
  double frame_rate_hz = 0, exposure_us = 0, gain_db = 0;
  optics::ActuatorEnvelope envelope;
};

SweepSetup sweep_setup(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                       double free_disk_mb, Violations& v) {
  SweepSetup s;
  const json& o = cfg.rig["optics"];
  const json& p = req.params;
  const auto cam = rig.camera->limits();
  s.frame_rate_hz = p.contains("frame_rate_hz") ? p["frame_rate_hz"].get<double>() : cam.max_frame_rate_hz;
  s.exposure_us = p.contains("exposure_us") ? p["exposure_us"].get<double>() : 0.9e6 / s.frame_rate_hz;
  coded_sweep_timing(req, cfg, rig, s.frame_rate_hz, s.exposure_us);
  s.gain_db = p.value("gain_db", 0.0);
  if (s.frame_rate_hz > cam.max_frame_rate_hz)
    v.add("frame_rate", "frame rate " + std::to_string(s.frame_rate_hz) + " fps exceeds the camera's " +
                            std::to_string(cam.max_frame_rate_hz) + " fps");
  if (s.exposure_us > 1e6 / s.frame_rate_hz)
    v.add("exposure_us", "exposure " + std::to_string(s.exposure_us) + " us is longer than the frame period");
  check_exposure(rig, s.exposure_us, s.gain_db, v);
  optics::SweepRequest r;
  r.focal_length_mm = o["focal_length_mm"];
  r.f_number = o["f_number"];
  r.pixel_pitch_um = o["pixel_pitch_um"];
  r.coc_px = p.contains("coc_px") ? p["coc_px"].get<double>() : o.value("coc_px", 2.0);
  r.frame_rate_hz = s.frame_rate_hz;
  r.z_min_m = p.value("z_min_m", 0.4);
  r.z_max_m = p.contains("z_max_m") && p["z_max_m"].is_number() ? p["z_max_m"].get<double>() : kInf;
  r.exposure_s = s.exposure_us * 1e-6;
  const json focus = cfg.rig.value("focus", json::object());
  r.mechanism = focus.value("mechanism", "sensor") == "lens" ? optics::FocusMechanism::lens
                                                             : optics::FocusMechanism::sensor;
  if (!(r.z_max_m > r.z_min_m))
    throw CaptureError(Kind::invalid_params, "params.z_max_m",
                       "params.z_max_m: must be greater than z_min_m");
  if (r.z_min_m * 1000.0 <= r.focal_length_mm * 1.01)
    throw CaptureError(Kind::invalid_params, "params.z_min_m",
                       "params.z_min_m: must be farther than the focal length");
  std::optional<optics::ActuatorEnvelope> env;
  if (rig.focus) {
    const auto lim = rig.focus->limits();
    optics::ActuatorEnvelope e;
    e.min_mm = lim.min_mm;
    e.max_mm = lim.max_mm;
    e.max_speed_mm_s = lim.max_speed_mm_s;
    e.max_accel_mm_s2 = lim.max_accel_mm_s2;
    e.lens_sensor_mm_at_zero = focus.value("lens_sensor_mm_at_zero", r.focal_length_mm);
    e.mm_per_unit = focus.value("mm_per_unit", 1.0);
    env = e;
    s.envelope = e;
  } else {
    v.add("focus_actuator", "this rig has no focus actuator; a sweep needs one");
  }
  check_sweep_size(r, cfg, free_disk_mb, v);
  r.max_frames = cfg.limits.max_frames_per_stack;
  try {
    s.plan = optics::plan_sweep(r, env);
  } catch (const std::logic_error& e) {
    throw CaptureError(Kind::invalid_params, "params", std::string("params: ") + e.what());
  }
  for (const auto& pv : s.plan.violations) v.add(pv.limit, pv.message);
  for (const auto& sg : s.plan.suggestions) v.suggestions.push_back(sg);
  return s;
}

// A coded sweep's frame k shows params.apertures[k mod n]; an ordinary sweep leaves the aperture.
json plan_frames_sweep(const SweepSetup& s, const json& params) {
  const json none = json::array();
  const json& patterns =
      params.contains("apertures") && params["apertures"].is_array() ? params["apertures"] : none;
  json frames = json::array();
  for (const auto& f : s.plan.frames)
    frames.push_back(
        {{"index", f.index},
         {"time_s", f.t_mid_s},
         {"actuator_mm", f.actuator_mm},
         {"lens_sensor_mm", f.lens_sensor_mm},
         {"focus_distance_m", finite_or_null(f.focus_distance_m)},
         {"z_near_m", finite_or_null(f.z_near_m)},
         {"z_far_m", finite_or_null(f.z_far_m)},
         {"aperture_pattern",
          patterns.empty() ? json(nullptr) : patterns[static_cast<std::size_t>(f.index) % patterns.size()]},
         {"diffuser_in", false},
         {"exposure_us", s.exposure_us},
         {"gain_db", s.gain_db}});
  return frames;
}

// The sweep's part of the plan: its frames, the time to position and sweep, the derived figures.
void plan_sweep_capture(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                        double free_disk_mb, Violations& v, json& out) {
  SweepSetup s = sweep_setup(req, cfg, rig, free_disk_mb, v);
  check_common(cfg, s.plan.frame_count, free_disk_mb, v);
  out["frames"] = plan_frames_sweep(s, req.params);
  out["frame_count"] = s.plan.frame_count;
  // Positioning to the run-up start, the sweep itself, and the camera's first-frame latency.
  const double position_s = rig.focus ? std::abs(s.plan.actuator_run_up_start_mm - s.envelope.min_mm) /
                                            std::max(1e-9, s.envelope.max_speed_mm_s)
                                      : 0.0;
  out["estimated_time_s"] = position_s + 2 * s.plan.run_up_s + s.plan.total_time_s + 0.05;
  out["derived"] = {{"step_mm", s.plan.step_mm},
                    {"speed_mm_s", s.plan.speed_mm_s},
                    {"actuator_speed_mm_s", s.plan.actuator_speed_mm_s},
                    {"run_up_mm", s.plan.run_up_mm},
                    {"run_up_s", s.plan.run_up_s},
                    {"sweep_time_s", s.plan.total_time_s},
                    {"actuator_start_mm", s.plan.actuator_start_mm},
                    {"actuator_end_mm", s.plan.actuator_end_mm},
                    {"actuator_run_up_start_mm", s.plan.actuator_run_up_start_mm},
                    {"actuator_run_out_end_mm", s.plan.actuator_run_out_end_mm},
                    {"coc_mm", s.plan.coc_mm},
                    {"frame_rate_hz", s.frame_rate_hz},
                    {"exposure_us", s.exposure_us},
                    {"gain_db", s.gain_db},
                    {"covered_near_m", finite_or_null(s.plan.covered_near_m)},
                    {"covered_far_m", finite_or_null(s.plan.covered_far_m)}};
}

// The schedule of a capture of one or two exposures at one exposure time and gain: its frames, the
// time the last one ends (t, s), and what the plan derives on the way.
struct ExposureSchedule {
  double exposure_us = 0, gain_db = 0;
  json frames = json::array();
  double t = 0;
  json derived = json::object();

  // Exposure `index` starts now, with the pattern and diffuser state given; the clock runs on by it.
  void expose(int index, const json& aperture_pattern, bool diffuser_in) {
    frames.push_back({{"index", index},
                      {"time_s", t},
                      {"aperture_pattern", aperture_pattern},
                      {"diffuser_in", diffuser_in},
                      {"exposure_us", exposure_us},
                      {"gain_db", gain_db},
                      {"focus_distance_m", nullptr}});
    t += exposure_us * 1e-6;
  }
};

// coded_pair and coded_single: each exposure after the aperture modulator switches to its pattern,
// the patterns resolved ("auto": from the bank, for the noise level of the gain).
void schedule_coded(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                    int n, Violations& v, ExposureSchedule& sch) {
  const json& p = req.params;
  if (!rig.aperture)
    v.add("aperture_modulator", "this rig has no aperture modulator (LCoS); " + req.mode + " needs one");
  const double switch_s = rig.aperture ? std::max(rig.aperture->limits().switch_latency_ms * 1e-3,
                                                  1.0 / rig.aperture->limits().max_rate_hz)
                                       : 0.0;
  std::string pa, pb;
  if (req.mode == "coded_single") {
    const double sigma = sigma_for_gain(cfg.rig, sch.gain_db);
    pa = p.value("pattern", "auto") == "auto" ? bank_pattern_for_sigma(cfg, sigma)
                                              : p.value("pattern", "auto");
    sch.derived["sigma"] = sigma;
    sch.derived["pattern"] = pa;
  } else {
    pa = pair_pattern_spec(req, cfg, false);
    pb = pair_pattern_spec(req, cfg, true);
    sch.derived["pattern_a"] = pa;
    sch.derived["pattern_b"] = pb;
  }
  for (int i = 0; i < n; ++i) {
    sch.t += switch_s;
    sch.expose(i, i == 0 ? "A" : "B", false);
  }
}

// diffusion_pair: each exposure after the diffuser settles, the first without it, the second with it.
void schedule_diffusion(const drivers::Rig& rig, Violations& v, ExposureSchedule& sch) {
  if (!rig.diffuser)
    v.add("diffuser", "this rig has no diffuser device; diffusion_pair needs one (motorised or manual)");
  const double settle_s = rig.diffuser ? rig.diffuser->info().settle_ms * 1e-3 : 0.0;
  sch.derived["motorised_diffuser"] = rig.diffuser ? rig.diffuser->info().motorised : false;
  for (int i = 0; i < 2; ++i) {
    sch.t += settle_s;
    sch.expose(i, nullptr, i == 1);
  }
}

// The plan of coded_pair, coded_single or diffusion_pair: the exposures, their time and the limits
// they break.
void plan_exposure_capture(const CaptureRequest& req, const config::DaemonConfig& cfg,
                           const drivers::Rig& rig, double free_disk_mb, Violations& v, json& out) {
  const json& p = req.params;
  ExposureSchedule sch;
  sch.exposure_us = p.value("exposure_us", 20000.0);
  sch.gain_db = p.value("gain_db", 0.0);
  check_exposure(rig, sch.exposure_us, sch.gain_db, v);
  const int n = req.mode == "coded_single" ? 1 : 2;
  check_common(cfg, n, free_disk_mb, v);
  if (req.mode == "coded_pair" || req.mode == "coded_single")
    schedule_coded(req, cfg, rig, n, v, sch);
  else  // diffusion_pair
    schedule_diffusion(rig, v, sch);
  out["frames"] = sch.frames;
  out["frame_count"] = n;
  out["estimated_time_s"] = sch.t + 0.05;
  out["derived"] = sch.derived;
}

}  // namespace

double focus_distance_for_actuator(const config::DaemonConfig& cfg, double actuator_mm) {
  const json focus = cfg.rig.value("focus", json::object());
  const double f = cfg.rig["optics"]["focal_length_mm"];
  const double u = focus.value("lens_sensor_mm_at_zero", f) + focus.value("mm_per_unit", 1.0) * actuator_mm;
  return optics::focus_distance_m(f, u);
}

CaptureRequest parse_capture_request(const json& params) {
  CaptureRequest r;
  r.mode = params.at("mode");
  const json& modes = proto::method_schema()["capture_modes"];
  const json given = params.value("params", json::object());
  if (auto bad = proto::validate(modes[r.mode], given, "params.params"))
    throw CaptureError(Kind::invalid_params, bad->path, bad->path + ": " + bad->message);
  r.params = proto::apply_defaults(modes[r.mode], given);
  r.overflow_fail = params.value("overflow", "drop") == "fail";
  r.process = params.value("process", true);
  r.preset = params.value("preset", "");
  return r;
}

json plan_capture(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                  double free_disk_mb) {
  Violations v;
  json out{{"mode", req.mode}};
  if (req.mode == "sweep")
    plan_sweep_capture(req, cfg, rig, free_disk_mb, v, out);
  else
    plan_exposure_capture(req, cfg, rig, free_disk_mb, v, out);
  out["violations"] = v.list;
  out["suggestions"] = v.suggestions;
  out["feasible"] = v.list.empty();
  return out;
}

// ---- running -----------------------------------------------------------------------------------

std::uint64_t lost_frames_in_window(std::uint64_t gap, std::int64_t mid_ns, std::int64_t period_ns,
                                    std::int64_t window_begin_ns, std::int64_t window_end_ns) {
  if (period_ns <= 0) return gap;
  std::uint64_t in_window = 0;
  for (std::uint64_t j = 1; j <= gap; ++j) {
    const std::int64_t lost = mid_ns - static_cast<std::int64_t>(j) * period_ns;
    if (lost < window_begin_ns) break;
    in_window += lost <= window_end_ns;
  }
  return in_window;
}

namespace {

json run_sweep(Run& run) {
  Violations v;
  SweepSetup s = sweep_setup(run.req, run.ctx.cfg, run.ctx.rig, run.ctx.store.free_mb(), v);
  return run_sweep_capture(run, {s.plan, s.frame_rate_hz, s.exposure_us, s.gain_db, s.envelope.mm_per_unit});
}

void park_safely(drivers::Rig& rig) {
  try {
    if (rig.camera && rig.camera->streaming()) rig.camera->stop();
  } catch (...) {
  }
  try {
    if (rig.focus && rig.focus->connected()) {
      rig.focus->stop();
      rig.focus->park();
    }
  } catch (...) {
  }
}

// Trigger-to-exposure latency before a capture, when the rig profile asks for it with
// devices.trigger.latency_probe {output, input, pulses, period_ms, width_us}: pulses on the output
// line (the exposure trigger) timed against the rising edges of the input (the camera's strobe),
// with the camera not yet streaming. Null with a reason when the rig has no probe.
json probe_trigger_latency(CaptureContext& ctx) {
  const json& dev = ctx.cfg.rig.value("devices", json::object());
  const json probe = dev.contains("trigger") ? dev["trigger"].value("latency_probe", json()) : json();
  if (!ctx.rig.trigger || !probe.is_object())
    return {{"measured", false}, {"why", "the rig profile has no devices.trigger.latency_probe"}};
  const auto out = probe.value("output", std::string("exposure"));
  const auto in = probe.value("input", std::string("strobe"));
  const int pulses = probe.value("pulses", 8);
  const auto period = std::chrono::milliseconds(probe.value("period_ms", 5));
  const auto width = std::chrono::microseconds(probe.value("width_us", 100));
  try {
    const auto stats = drivers::measure_trigger_latency(*ctx.rig.trigger, out, in, pulses, width, period);
    json j = stats.to_json();
    j["measured"] = stats.observed > 0;
    j["output"] = out;
    j["input"] = in;
    if (stats.observed < stats.pulses)
      ctx.events.publish(
          "warning", {{"job", ctx.job_id},
                      {"code", "trigger_edges_missed"},
                      {"message", std::to_string(stats.pulses - stats.observed) + " of " +
                                      std::to_string(stats.pulses) + " strobe edges on '" + in +
                                      "' were not seen within " + std::to_string(period.count()) + " ms"}});
    return j;
  } catch (const drivers::DeviceError& e) {
    // Lines missing or the controller gone: the capture does not need the figure, so it goes on.
    ctx.events.publish("warning",
                       {{"job", ctx.job_id}, {"code", "trigger_probe_failed"}, {"message", e.what()}});
    return {{"measured", false}, {"why", std::string(e.device()) + ": " + e.what()}};
  }
}

// Refuses a plan that breaks a limit: the message names the first, the data lists every one.
void require_feasible(const json& plan) {
  if (plan["feasible"].get<bool>()) return;
  const auto& first = plan["violations"][0];
  throw CaptureError(first["limit"] == "max_frames_per_stack" || first["limit"] == "min_free_disk_mb"
                         ? Kind::limit_exceeded
                         : Kind::invalid_params,
                     "",
                     "the plan is not feasible: " + first["message"].get<std::string>() +
                         " (capture.plan lists every limit)",
                     {{"limit", first["limit"]}, {"violations", plan["violations"]}});
}

// Sessions a full disk cut off are recovered before the next capture, each with a warning.
void recover_deferred_sessions(CaptureContext& ctx) {
  for (const auto& id : ctx.store.recover_deferred())
    ctx.events.publish("warning", {{"job", ctx.job_id},
                                   {"code", "session_recovered"},
                                   {"message", "session " + id + " (cut off by a full disk) was recovered"}});
}

// The capture's session. The sync strategy is in meta.json from the start; the run adds its report
// when it ends. When the session cannot be created the daemon goes back to idle and the capture
// fails with an io_error.
std::unique_ptr<SessionWriter> create_session(const CaptureRequest& req, CaptureContext& ctx,
                                              const json& plan, const sync::SyncConfig& sync_cfg) {
  json meta{{"rig", ctx.cfg.rig},
            {"plan", plan},
            {"params", req.params},
            {"sync", {{"strategy", sync::to_string(sync_cfg.strategy)}}}};
  // The frames' significant bits as the camera delivers them: an offline run scales them as the
  // live pipeline did.
  if (ctx.rig.camera) meta["bit_depth"] = ctx.rig.camera->settings().bit_depth;
  try {
    return ctx.store.create(req.mode, meta);
  } catch (const SessionError& e) {
    ctx.state.transition(State::idle, "session could not be created");
    throw CaptureError(Kind::io_error, "", e.what(), {{"path", ctx.store.root().string()}});
  } catch (const imageio::ImageIoError& e) {
    ctx.state.transition(State::idle, "session could not be created");
    throw CaptureError(Kind::io_error, "", std::string("cannot create the session: ") + e.what(),
                       {{"path", e.path().string()}});
  }
}

// Writes the session's final meta.json with the status, the counters and the trigger latency. On a
// full disk it cannot be written: the session keeps its partial files and is recovered at the next
// capture (or start). Returns the error, empty when it was written.
// What meta.json gets beside the session's own fields when it is finished: the mode's records,
// the counters and the trigger latency.
json session_extra(const Run& run, const json& latency) {
  json extra = run.meta_extra;
  extra["counters"] = run.ctx.counters.to_json();
  extra["trigger_latency"] = latency;
  return extra;
}

std::string finish_session(Run& run, const json& extra, const std::string& status,
                           const std::string& reason) {
  try {
    run.session->finish(status, reason, extra);
    return {};
  } catch (const imageio::ImageIoError& e) {
    run.ctx.store.defer_recovery(run.session->id());
    run.warn("session_not_finalised", "session " + run.session->id() + ": " + e.what() +
                                          "; its frames are kept and recovered at the next capture");
    return e.what();
  }
}

// The trigger latency probe, then the mode's capture. When either fails the rig is parked and the
// session finished (incomplete when frames were saved, else failed) before the error goes on, a
// device's as a CaptureError.
json run_mode_capture(Run& run, json& latency) {
  CaptureContext& ctx = run.ctx;
  try {
    latency = probe_trigger_latency(ctx);
    if (ctx.on_trigger_latency) ctx.on_trigger_latency(latency);
    return run.req.mode == "sweep" ? run_sweep(run) : run_pair_capture(run);
  } catch (const CaptureError& e) {
    park_safely(ctx.rig);
    finish_session(run, session_extra(run, latency), run.saved > 0 ? "incomplete" : "failed", e.what());
    throw;
  } catch (const drivers::DeviceError& e) {
    park_safely(ctx.rig);
    finish_session(run, session_extra(run, latency), run.saved > 0 ? "incomplete" : "failed",
                   std::string(e.device()) + ": " + e.what());
    throw device_error(e);
  }
}

}  // namespace

json run_capture(const CaptureRequest& req, CaptureContext& ctx) {
  ctx.counters.reset_capture();
  const json plan = plan_capture(req, ctx.cfg, ctx.rig, ctx.store.free_mb());
  require_feasible(plan);
  const sync::SyncConfig sync_cfg = sync_config(req, ctx.cfg);  // a bad rig.sync is refused before arming
  ctx.state.transition(State::armed, req.mode);
  recover_deferred_sessions(ctx);
  Run run{req, ctx, nullptr, 0, json::object(), {}};
  run.session = create_session(req, ctx, plan, sync_cfg);
  ctx.on_session(run.session->id());
  json latency;
  json result = run_mode_capture(run, latency);
  // Every slot verified, or the session is incomplete with the failed slots named.
  const std::string status = run.incomplete_reason.empty() ? "complete" : "incomplete";
  result["trigger_latency"] = latency;
  result["status"] = status;
  if (!run.incomplete_reason.empty()) result["status_reason"] = run.incomplete_reason;
  result["session"] = run.session->id();
  result["path"] = run.session->dir().string();
  result["counters"] = ctx.counters.to_json();
  const json extra = session_extra(run, latency);
  // Parks the rig and finishes the session; throws when the session cannot be finalised.
  auto finish = [status, extra, &rig = ctx.rig](Run& r) {
    park_safely(rig);
    if (const std::string err = finish_session(r, extra, status, r.incomplete_reason); !err.empty())
      throw CaptureError(Kind::io_error, "",
                         "all frames were captured but the session could not be finalised: " + err +
                             " (free space; the session is recovered at the next capture)",
                         {{"path", (r.session->dir() / "meta.json").string()}, {"session", r.session->id()}});
  };
  // The pipeline takes a streamed sweep's frames from memory: the actuator's travel to its park
  // position and the stack's sync to disk need not hold it up.
  if (ctx.finish_later && ctx.streamed) {
    json meta = run.session->finished_meta(status, run.incomplete_reason, extra);
    auto owned = std::make_shared<Run>(std::move(run));
    ctx.finishing = std::make_shared<CaptureFinishing>(
        std::move(meta), std::async(std::launch::async, [owned, finish] { finish(*owned); }).share());
    return result;
  }
  finish(run);
  return result;
}

}  // namespace psfcam::daemon
