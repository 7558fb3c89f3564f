#include "psfcam/daemon/sequencer.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <deque>
#include <fstream>
#include <limits>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "psfcam/daemon/pattern_files.hpp"
#include "psfcam/drivers/mock/mock.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/optics/sweep_plan.hpp"
#include "psfcam/optics/thin_lens.hpp"
#include "psfcam/pipeline/coded/aperture_jobs.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/streaming.hpp"
#include "psfcam/proto/protocol.hpp"
#include "psfcam/proto/schema.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using nlohmann::json;
using proto::ErrorCode;
using proto::RpcError;

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

json finite_or_null(double x) { return std::isfinite(x) ? json(x) : json(nullptr); }

RpcError device_error(const drivers::DeviceError& e) {
  return RpcError(e.kind() == drivers::ErrorKind::invalid_setting ? ErrorCode::invalid_params : ErrorCode::device_error,
                  e.device() + ": " + e.what(),
                  {{"device", e.device()}, {"kind", drivers::to_string(e.kind())}, {"field", e.field()}});
}

}  // namespace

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
    throw RpcError(ErrorCode::invalid_params, std::string("rig sensor.noise_calibration: ") + e.what(),
                   {{"field", "rig.sensor.noise_calibration"}});
  }
}

namespace {

// Bank pattern for a noise level (§3.4.2): the one optimised for the nearest σ (log scale).
// Falls back to the circular aperture when the bank is empty, and says so in the plan.
std::string bank_pattern_for_sigma(const config::DaemonConfig& cfg, double sigma) {
  try {
    return pipeline::select_bank_pattern(sigma, aperture_bank(cfg)).string();
  } catch (const pipeline::PipelineError&) {
    return "circular";
  }
}

// ---- planning ----------------------------------------------------------------------------------

struct Violations {
  json list = json::array();
  json suggestions = json::array();
  void add(const std::string& limit, const std::string& message) { list.push_back({{"limit", limit}, {"message", message}}); }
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
    throw RpcError(ErrorCode::invalid_params, std::string("params: ") + e.what(), {{"field", "params"}});
  }
  if (count <= cfg.limits.max_frames_per_stack) return;
  check_common(cfg, count, free_disk_mb, v);
  throw RpcError(ErrorCode::limit_exceeded,
                 "max_frames_per_stack: the sweep needs " + count_text(count) + " frames, the limit is " +
                     std::to_string(cfg.limits.max_frames_per_stack) +
                     " (raise coc_px or narrow the depth range)",
                 {{"limit", "max_frames_per_stack"},
                  {"field", "params.params"},
                  {"frame_count", count},
                  {"value", cfg.limits.max_frames_per_stack},
                  {"violations", v.list}});
}

void check_exposure(const drivers::Rig& rig, double exposure_us, double gain_db, Violations& v) {
  const auto lim = rig.camera->limits();
  if (exposure_us < lim.min_exposure_us || exposure_us > lim.max_exposure_us)
    v.add("exposure_us", "exposure " + std::to_string(exposure_us) + " us is outside the camera's [" +
                             std::to_string(lim.min_exposure_us) + ", " + std::to_string(lim.max_exposure_us) + "] us");
  if (gain_db > lim.max_gain_db)
    v.add("gain_db", "gain " + std::to_string(gain_db) + " dB exceeds the camera's " + std::to_string(lim.max_gain_db) + " dB");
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
  r.mechanism = focus.value("mechanism", "sensor") == "lens" ? optics::FocusMechanism::lens : optics::FocusMechanism::sensor;
  if (!(r.z_max_m > r.z_min_m))
    throw RpcError(ErrorCode::invalid_params, "params.z_max_m: must be greater than z_min_m", {{"field", "params.z_max_m"}});
  if (r.z_min_m * 1000.0 <= r.focal_length_mm * 1.01)
    throw RpcError(ErrorCode::invalid_params, "params.z_min_m: must be farther than the focal length", {{"field", "params.z_min_m"}});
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
    throw RpcError(ErrorCode::invalid_params, std::string("params: ") + e.what(), {{"field", "params"}});
  }
  for (const auto& pv : s.plan.violations) v.add(pv.limit, pv.message);
  for (const auto& sg : s.plan.suggestions) v.suggestions.push_back(sg);
  return s;
}

json plan_frames_sweep(const SweepSetup& s) {
  json frames = json::array();
  for (const auto& f : s.plan.frames)
    frames.push_back({{"index", f.index}, {"time_s", f.t_mid_s}, {"actuator_mm", f.actuator_mm},
                      {"lens_sensor_mm", f.lens_sensor_mm}, {"focus_distance_m", finite_or_null(f.focus_distance_m)},
                      {"z_near_m", finite_or_null(f.z_near_m)}, {"z_far_m", finite_or_null(f.z_far_m)},
                      {"aperture_pattern", nullptr}, {"diffuser_in", false}, {"exposure_us", s.exposure_us},
                      {"gain_db", s.gain_db}});
  return frames;
}

double focus_distance_for_actuator(const config::DaemonConfig& cfg, double actuator_mm) {
  const json focus = cfg.rig.value("focus", json::object());
  const double f = cfg.rig["optics"]["focal_length_mm"];
  const double u = focus.value("lens_sensor_mm_at_zero", f) + focus.value("mm_per_unit", 1.0) * actuator_mm;
  return optics::focus_distance_m(f, u);
}

}  // namespace

CaptureRequest parse_capture_request(const json& params) {
  CaptureRequest r;
  r.mode = params.at("mode");
  const json& modes = proto::method_schema()["capture_modes"];
  const json given = params.value("params", json::object());
  if (auto bad = proto::validate(modes[r.mode], given, "params.params"))
    throw RpcError(ErrorCode::invalid_params, bad->path + ": " + bad->message, {{"field", bad->path}});
  r.params = proto::apply_defaults(modes[r.mode], given);
  r.overflow_fail = params.value("overflow", "drop") == "fail";
  r.process = params.value("process", true);
  return r;
}

json plan_capture(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig, double free_disk_mb) {
  Violations v;
  json out{{"mode", req.mode}};
  const json& p = req.params;
  if (req.mode == "sweep") {
    SweepSetup s = sweep_setup(req, cfg, rig, free_disk_mb, v);
    check_common(cfg, s.plan.frame_count, free_disk_mb, v);
    out["frames"] = plan_frames_sweep(s);
    out["frame_count"] = s.plan.frame_count;
    // Positioning to the run-up start, the sweep itself, and the camera's first-frame latency.
    const double position_s = rig.focus ? std::abs(s.plan.actuator_run_up_start_mm - s.envelope.min_mm) /
                                                  std::max(1e-9, s.envelope.max_speed_mm_s) : 0.0;
    out["estimated_time_s"] = position_s + 2 * s.plan.run_up_s + s.plan.total_time_s + 0.05;
    out["derived"] = {{"step_mm", s.plan.step_mm}, {"speed_mm_s", s.plan.speed_mm_s},
                      {"actuator_speed_mm_s", s.plan.actuator_speed_mm_s}, {"run_up_mm", s.plan.run_up_mm},
                      {"run_up_s", s.plan.run_up_s}, {"sweep_time_s", s.plan.total_time_s},
                      {"actuator_start_mm", s.plan.actuator_start_mm}, {"actuator_end_mm", s.plan.actuator_end_mm},
                      {"actuator_run_up_start_mm", s.plan.actuator_run_up_start_mm},
                      {"actuator_run_out_end_mm", s.plan.actuator_run_out_end_mm},
                      {"coc_mm", s.plan.coc_mm}, {"frame_rate_hz", s.frame_rate_hz}, {"exposure_us", s.exposure_us},
                      {"gain_db", s.gain_db}, {"covered_near_m", finite_or_null(s.plan.covered_near_m)},
                      {"covered_far_m", finite_or_null(s.plan.covered_far_m)}};
  } else {
    const double exposure = p.value("exposure_us", 20000.0), gain = p.value("gain_db", 0.0);
    check_exposure(rig, exposure, gain, v);
    const int n = req.mode == "coded_single" ? 1 : 2;
    check_common(cfg, n, free_disk_mb, v);
    json frames = json::array();
    double t = 0;
    json derived = json::object();
    if (req.mode == "coded_pair" || req.mode == "coded_single") {
      if (!rig.aperture) v.add("aperture_modulator", "this rig has no aperture modulator (LCoS); " + req.mode + " needs one");
      const double switch_s = rig.aperture ? std::max(rig.aperture->limits().switch_latency_ms * 1e-3,
                                                      1.0 / rig.aperture->limits().max_rate_hz) : 0.0;
      std::string pa, pb;
      if (req.mode == "coded_single") {
        const double sigma = sigma_for_gain(cfg.rig, gain);
        pa = p.value("pattern", "auto") == "auto" ? bank_pattern_for_sigma(cfg, sigma) : p.value("pattern", "auto");
        derived["sigma"] = sigma;
        derived["pattern"] = pa;
      } else {
        pa = p.value("pattern_a", "pair-a");
        pb = p.value("pattern_b", "pair-b");
        derived["pattern_a"] = pa;
        derived["pattern_b"] = pb;
      }
      for (int i = 0; i < n; ++i) {
        t += switch_s;
        frames.push_back({{"index", i}, {"time_s", t}, {"aperture_pattern", i == 0 ? "A" : "B"}, {"diffuser_in", false},
                          {"exposure_us", exposure}, {"gain_db", gain}, {"focus_distance_m", nullptr}});
        t += exposure * 1e-6;
      }
    } else {  // diffusion_pair
      if (!rig.diffuser) v.add("diffuser", "this rig has no diffuser device; diffusion_pair needs one (motorised or manual)");
      const double settle_s = rig.diffuser ? rig.diffuser->info().settle_ms * 1e-3 : 0.0;
      derived["motorised_diffuser"] = rig.diffuser ? rig.diffuser->info().motorised : false;
      for (int i = 0; i < 2; ++i) {
        t += settle_s;
        frames.push_back({{"index", i}, {"time_s", t}, {"aperture_pattern", nullptr}, {"diffuser_in", i == 1},
                          {"exposure_us", exposure}, {"gain_db", gain}, {"focus_distance_m", nullptr}});
        t += exposure * 1e-6;
      }
    }
    out["frames"] = frames;
    out["frame_count"] = n;
    out["estimated_time_s"] = t + 0.05;
    out["derived"] = derived;
  }
  out["violations"] = v.list;
  out["suggestions"] = v.suggestions;
  out["feasible"] = v.list.empty();
  return out;
}

// ---- running -----------------------------------------------------------------------------------

namespace {

struct Run {
  const CaptureRequest& req;
  CaptureContext& ctx;
  std::unique_ptr<SessionWriter> session;
  int saved = 0;

  void check_cancel() {
    if (ctx.cancel) throw RpcError(ErrorCode::cancelled, "capture aborted", {});
  }
  void check_disk() {
    if (ctx.store.free_mb() < ctx.cfg.limits.min_free_disk_mb)
      throw RpcError(ErrorCode::limit_exceeded,
                     "min_free_disk_mb: the data dir has less than " +
                         std::to_string(static_cast<int>(ctx.cfg.limits.min_free_disk_mb)) + " MiB free; capture stopped",
                     {{"limit", "min_free_disk_mb"}});
  }
  void save(const drivers::Frame& f, json record) {
    record["index"] = saved;
    record["sequence"] = f.frame_id;
    record["sensor_timestamp_ns"] = f.sensor_timestamp_ns;
    record["host_monotonic_ns"] = f.host_monotonic_ns;
    record["host_realtime_ns"] = f.host_realtime_ns;
    record["exposure_us"] = f.exposure_us;
    record["gain_db"] = f.gain_db;
    if (saved % 8 == 0) check_disk();
    try {
      session->add_frame(f.image, record);
    } catch (const imageio::ImageIoError& e) {
      throw RpcError(ErrorCode::io_error, std::string("saving frame failed: ") + e.what(), {{"path", e.path().string()}});
    }
    ++saved;
    ctx.counters.saved = static_cast<std::uint64_t>(saved);
    json ev = record;
    ev["job"] = ctx.job_id;
    ev["session"] = session->id();
    ctx.events.publish("frame", ev);
  }
  void warn(const std::string& code, const std::string& message) {
    ctx.events.publish("warning", {{"job", ctx.job_id}, {"code", code}, {"message", message}});
  }
};

// Exposure plus two frame periods, and never under 3 s: a camera silent that long has stalled (a
// simulated camera rendering a state it has not prepared can take a second or two per frame).
std::chrono::milliseconds frame_timeout(double exposure_us, double frame_rate_hz) {
  return std::chrono::milliseconds(std::max(3000, static_cast<int>(exposure_us * 1e-3 + 2000.0 / frame_rate_hz + 250)));
}

drivers::Frame wait_one(drivers::Camera& cam, std::chrono::milliseconds timeout) {
  auto f = cam.wait_frame(timeout);
  if (!f)
    throw RpcError(ErrorCode::device_error, cam.name() + ": no frame within " + std::to_string(timeout.count()) + " ms",
                   {{"device", cam.name()}, {"kind", "timeout"}});
  return std::move(*f);
}

// Position readback history, to interpolate the actuator position at any instant. Filled by a
// poller thread at a fixed rate during the ramp, so the history does not depend on when frames
// reach the host (a late frame is still placed by the readback around its own exposure).
struct Readback {
  mutable std::mutex m;
  std::deque<drivers::PositionSample> samples;
  void add(const drivers::PositionSample& s) {
    std::lock_guard lk(m);
    samples.push_back(s);
    if (samples.size() > (1u << 17)) samples.pop_front();
  }
  double at(std::int64_t t_ns) const {
    std::lock_guard lk(m);
    if (samples.empty()) return std::nan("");
    if (samples.size() == 1) return samples.front().position_mm;
    // Bracketing samples (or the first/last two, to extrapolate a little).
    auto it = std::lower_bound(samples.begin(), samples.end(), t_ns,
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

// Polls the actuator's position every `period` until destroyed. A read that fails (device lost)
// ends the polling; the capture loop then meets the loss through the camera or the final checks.
class ReadbackPoller {
 public:
  ReadbackPoller(drivers::FocusActuator& focus, Readback& rb, std::chrono::microseconds period)
      : thread_([this, &focus, &rb, period] {
          while (!stop_) {
            try {
              rb.add(focus.position());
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

}  // namespace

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

SweepSlots::Placement SweepSlots::place(double along) {
  const double tolerance = 0.5 * step_;
  if (std::isnan(phase_)) {
    if (along < -tolerance) return {};  // still in the run-up
    // The first frame inside the sweep is slot 0 unless it is clearly past it (a dropped first
    // frame): with readback noise a frame half a step off may fall either side of the run-up's
    // edge, and the one after it must then still be slot 0.
    const double first = along < 0.75 * step_ ? 0.0 : std::round(along / step_);
    phase_ = along - step_ * first;
  }
  const double u = along - phase_;
  if (u < -tolerance) return {};
  if (u > (slots_ - 1) * step_ + tolerance) return {Where::done, -1};
  const int slot = static_cast<int>(std::lround(u / step_));
  if (slot < 0 || slot >= slots_) return {};
  return {Where::slot, slot};
}

namespace {

void prepare_renderer(drivers::Rig& rig, const std::vector<sim::OpticalState>& states) {
  if (!rig.mock_world) return;
  auto world = std::static_pointer_cast<drivers::mock::World>(rig.mock_world);
  if (world->renderer) world->renderer->prepare(states);
}

json run_sweep(Run& run) {
  CaptureContext& ctx = run.ctx;
  Violations v;
  SweepSetup s = sweep_setup(run.req, ctx.cfg, ctx.rig, ctx.store.free_mb(), v);
  drivers::Camera& cam = *ctx.rig.camera;
  drivers::FocusActuator& focus = *ctx.rig.focus;
  const auto& plan = s.plan;
  const int n = plan.frame_count;
  const double dir = plan.actuator_end_mm >= plan.actuator_start_mm ? 1.0 : -1.0;
  const double step_act = n > 1 ? std::abs(plan.actuator_end_mm - plan.actuator_start_mm) / (n - 1)
                                : plan.step_mm / std::max(1e-12, s.envelope.mm_per_unit);
  ctx.counters.expected = static_cast<std::uint64_t>(n);

  // Render-ahead hint for the simulated camera.
  {
    std::vector<sim::OpticalState> states;
    const double half = 0.5 * s.exposure_us * 1e-6 * plan.actuator_speed_mm_s * dir;
    const auto cs = cam.settings();
    for (const auto& f : plan.frames) {
      sim::OpticalState os;
      os.focus_start_mm = f.actuator_mm - half;
      os.focus_end_mm = f.actuator_mm + half;
      os.exposure_us = s.exposure_us;
      os.gain_db = s.gain_db;
      os.frame_index = static_cast<std::uint64_t>(f.index);
      os.width = cs.width;
      os.height = cs.height;
      os.bit_depth = cs.bit_depth;
      states.push_back(os);
    }
    // The actuator also rests at the run-up start and the run-out end while frames stream, so the
    // renderer can place every frame of the ramp between prepared states.
    for (const double rest : {plan.actuator_run_up_start_mm, plan.actuator_run_out_end_mm}) {
      if (states.empty()) break;
      sim::OpticalState os = states.front();
      os.focus_start_mm = os.focus_end_mm = rest;
      states.push_back(os);
    }
    ctx.progress(0.0, "preparing");
    prepare_renderer(ctx.rig, states);
  }

  // Arm: camera configured, actuator at the run-up start.
  drivers::CameraSettings cs = cam.settings();
  cs.frame_rate_hz = s.frame_rate_hz;
  cs.exposure_us = s.exposure_us;
  cs.gain_db = s.gain_db;
  cs.trigger = drivers::TriggerMode::free_run;
  cam.configure(cs);
  focus.move_to(plan.actuator_run_up_start_mm, focus.limits().max_speed_mm_s);
  focus.wait_idle(std::chrono::milliseconds(static_cast<int>(
      5000 + 2000.0 * std::abs(focus.limits().max_mm - focus.limits().min_mm) / focus.limits().max_speed_mm_s)));
  run.check_cancel();
  cam.start(static_cast<std::size_t>(n) + 16);
  ctx.state.transition(State::capturing, "sweep of " + std::to_string(n) + " frames");

  // Live path: each frame goes into the in-focus accumulation as it arrives (buffers for the whole
  // plan allocated here), so the pipeline after the capture has only the index maps left to do.
  std::shared_ptr<pipeline::sweep::StreamingAllInFocus> live;
  if (run.req.process && ctx.cfg.run_pipeline_after_capture) {
    try {
      // The batch stage smooths the weights' input for noisy stacks (SweepParams::aif_prefilter
      // auto); sweep exposures are short and every simulated rig is that noisy, so the live sums
      // use it. For a clean stack the batch stage recomputes the in-focus image and says so.
      pipeline::sweep::AllInFocusParams live_params;
      live_params.prefilter = true;
      live = std::make_shared<pipeline::sweep::StreamingAllInFocus>(cv::Size(cs.width, cs.height), n, cs.bit_depth,
                                                                    live_params);
    } catch (const std::exception& e) {
      run.warn("live_pipeline_off", std::string("frames are processed after the capture: ") + e.what());
    }
  }

  Readback rb;
  rb.add(focus.position());
  // Eight readings per frame step, between 0.5 and 5 ms apart.
  const auto poll = std::chrono::microseconds(static_cast<std::int64_t>(
      std::clamp(1e6 / s.frame_rate_hz / 8.0, 500.0, 5000.0)));
  ReadbackPoller poller(focus, rb, poll);
  const auto timeout = frame_timeout(s.exposure_us, s.frame_rate_hz);
  // Start the ramp on the camera's frame clock: command it so that, after the actuator's latency and
  // its run-up, it reaches the first frame's exposure edge as a frame's exposure begins. The frames
  // then land on the planned positions instead of at an arbitrary phase. Needs a sensor clock on
  // the host's monotonic clock (otherwise the phase is only measured; see SweepSlots).
  bool ramp_aligned = false;
  if (auto first = cam.wait_frame(timeout); first && first->sensor_clock_is_monotonic) {
    const auto period_ns = static_cast<std::int64_t>(1e9 / s.frame_rate_hz);
    const auto lead_ns = static_cast<std::int64_t>((focus.limits().latency_ms * 1e-3 + plan.run_up_s) * 1e9);
    const std::int64_t earliest = drivers::monotonic_ns() + 1'000'000 + lead_ns;  // 1 ms to spare
    const std::int64_t k = std::max<std::int64_t>(0, (earliest - first->sensor_timestamp_ns + period_ns - 1) / period_ns);
    const std::int64_t command_at = first->sensor_timestamp_ns + k * period_ns - lead_ns;
    const std::int64_t wait_ns = command_at - drivers::monotonic_ns();
    if (wait_ns > 0 && wait_ns < 2 * period_ns + lead_ns) {
      std::this_thread::sleep_for(std::chrono::nanoseconds(wait_ns));
      ramp_aligned = true;
    }
  }
  // Frames exposed before the ramp is commanded show the actuator at rest at the run-up start. The
  // run-up can be shorter than half a step, so their position alone would put them in slot 0.
  const std::int64_t t_move = drivers::monotonic_ns();
  focus.move_to(plan.actuator_run_out_end_mm, plan.actuator_speed_mm_s);
  const std::int64_t t_cmd = drivers::monotonic_ns();
  // The ramp lasts run-up + sweep + run-out, plus the actuator's latency. The loop ends on the
  // frames' own clock: at the first frame exposed after the ramp, or when every slot is filled, or
  // when the camera falls silent for a frame timeout. A camera that delivers late (a simulated one
  // rendering full-size frames, a congested link) still has each frame matched by its timestamp;
  // the wall-clock limit is only the last resort against a camera that streams but never advances.
  const std::int64_t ramp_end = t_cmd + static_cast<std::int64_t>(
      (2 * plan.run_up_s + plan.total_time_s + focus.limits().latency_ms * 1e-3 + 0.5) * 1e9);
  const std::int64_t deadline = ramp_end + static_cast<std::int64_t>(1.5e9) +
                                static_cast<std::int64_t>(n) * static_cast<std::int64_t>(timeout.count()) * 1'000'000;
  std::vector<bool> filled(static_cast<std::size_t>(n), false);
  std::int64_t clock_offset = std::numeric_limits<std::int64_t>::max();
  std::uint64_t last_id = 0;
  bool have_id = false;
  SweepSlots slots(n, step_act);
  while (drivers::monotonic_ns() < deadline) {
    run.check_cancel();
    auto fr = cam.wait_frame(timeout);
    if (!fr) {
      run.warn("frame_timeout", "no frame within " + std::to_string(timeout.count()) + " ms");
      break;
    }
    // The sensor timestamp is on the camera's clock; map it to the host clock the actuator
    // readback uses. The smallest (arrival − exposure end) seen so far bounds the clock offset
    // plus the transfer time; its error (the transfer time, ~1 ms) moves the interpolated position
    // by speed × 1 ms, a tenth of a frame step at the planned speed.
    const auto exposure_ns = static_cast<std::int64_t>(fr->exposure_us * 1e3);
    clock_offset = fr->sensor_clock_is_monotonic
                       ? 0
                       : std::min(clock_offset, fr->host_monotonic_ns - fr->sensor_timestamp_ns - exposure_ns);
    const std::int64_t mid = fr->sensor_timestamp_ns + clock_offset + exposure_ns / 2;
    if (have_id && fr->frame_id > last_id + 1) {
      // Lost frames count as dropped where they were exposed during the ramp, one frame period
      // apart before this one; frames lost while the stage was at rest before it (the camera
      // free-runs from its start) could not have filled a slot.
      const std::uint64_t in_sweep = lost_frames_in_window(fr->frame_id - last_id - 1, mid,
                                                           static_cast<std::int64_t>(1e9 / s.frame_rate_hz), t_move, ramp_end);
      if (in_sweep > 0) {
        ctx.counters.dropped += in_sweep;
        run.warn("frame_dropped", std::to_string(in_sweep) + " frame(s) exposed during the sweep lost before sequence " +
                                      std::to_string(fr->frame_id));
      }
    }
    have_id = true;
    last_id = fr->frame_id;
    if (mid > ramp_end) break;  // exposed after the ramp: nothing later can fill a slot
    if (mid < t_move) continue;  // at rest before the ramp
    const double pos = rb.at(mid);
    const SweepSlots::Placement at = slots.place((pos - plan.actuator_start_mm) * dir);
    if (at.where == SweepSlots::Where::run_up) continue;
    if (at.where == SweepSlots::Where::done) break;  // past the last frame: the sweep is done
    const int slot = at.slot;
    ctx.counters.acquired += 1;
    if (filled[static_cast<std::size_t>(slot)]) {
      ctx.counters.duplicate += 1;
      run.warn("frame_duplicate", "a second frame for schedule slot " + std::to_string(slot) + " was discarded");
      continue;
    }
    const double late_ms =
        static_cast<double>(fr->host_monotonic_ns - (fr->sensor_timestamp_ns + clock_offset + exposure_ns)) * 1e-6;
    if (late_ms > 2000.0 / s.frame_rate_hz + 20.0) {
      ctx.counters.late += 1;
      run.warn("frame_late", "frame " + std::to_string(fr->frame_id) + " arrived " + std::to_string(late_ms) + " ms after readout");
      if (run.req.overflow_fail)
        throw RpcError(ErrorCode::limit_exceeded, "overflow policy 'fail': a frame arrived late", {{"limit", "overflow"}});
    }
    filled[static_cast<std::size_t>(slot)] = true;
    json rec{{"slot", slot},
             {"commanded_position_mm", plan.frames[static_cast<std::size_t>(slot)].actuator_mm},
             {"measured_position_mm", pos},
             {"aperture_pattern", nullptr},
             {"diffuser_in", false}};
    const double z = focus_distance_for_actuator(ctx.cfg, pos);
    rec["focus_distance_m"] = finite_or_null(z);
    if (!std::isfinite(z)) rec["focus_at_infinity"] = true;
    run.save(*fr, rec);
    if (live) {
      try {
        live->push(fr->image, slot);
      } catch (const std::exception& e) {
        live.reset();
        run.warn("live_pipeline_off", std::string("frames are processed after the capture: ") + e.what());
      }
    }
    ctx.progress(static_cast<double>(run.saved) / n * 0.9, "capturing");
    json pe{{"job", ctx.job_id}, {"kind", "capture"}, {"stage", "capturing"}, {"fraction", static_cast<double>(run.saved) / n},
            {"frames_acquired", run.saved}, {"frames_expected", n}};
    ctx.events.publish("progress", pe);
    if (run.saved == n) break;
  }
  cam.stop();
  focus.stop();
  int missing = 0;
  for (bool f : filled) missing += f ? 0 : 1;
  ctx.counters.missing = static_cast<std::uint64_t>(missing);
  if (missing > 0) {
    run.warn("frames_missing", std::to_string(missing) + " of " + std::to_string(n) + " scheduled frames were not captured");
    if (run.req.overflow_fail)
      throw RpcError(ErrorCode::limit_exceeded, "overflow policy 'fail': " + std::to_string(missing) + " frame(s) missing",
                     {{"limit", "overflow"}});
  }
  if (live && live->complete()) {
    try {
      // The weights' coarse tier, where the stack needs it, runs once the frames are all in.
      live->finish();
      ctx.streamed = live;
    } catch (const std::exception& e) {
      run.warn("live_pipeline_off", std::string("frames are processed after the capture: ") + e.what());
    }
  }
  return {{"frames_expected", n}, {"frames_saved", run.saved}, {"missing", missing},
          {"streamed_to_pipeline", live ? live->pushed() : 0},
          {"schedule_phase_steps", std::isnan(slots.phase_steps()) ? json(nullptr) : json(slots.phase_steps())},
          {"ramp_on_frame_clock", ramp_aligned}};
}

json run_pair(Run& run) {
  CaptureContext& ctx = run.ctx;
  const json& p = run.req.params;
  drivers::Camera& cam = *ctx.rig.camera;
  const double exposure = p.value("exposure_us", 20000.0), gain = p.value("gain_db", 0.0);
  const std::string mode = run.req.mode;
  const int n = mode == "coded_single" ? 1 : 2;
  ctx.counters.expected = static_cast<std::uint64_t>(n);
  json apertures = json::object();
  std::vector<std::string> labels;
  if (mode != "diffusion_pair") {
    if (!ctx.rig.aperture) throw RpcError(ErrorCode::invalid_state, "this rig has no aperture modulator", {{"field", "mode"}});
    std::vector<std::pair<std::string, std::string>> specs;
    if (mode == "coded_single") {
      const std::string spec = p.value("pattern", "auto") == "auto"
                                   ? bank_pattern_for_sigma(ctx.cfg, sigma_for_gain(ctx.cfg.rig, gain))
                                   : p.value("pattern", "auto");
      specs.emplace_back("A", spec);
    } else {
      specs.emplace_back("A", p.value("pattern_a", "pair-a"));
      specs.emplace_back("B", p.value("pattern_b", "pair-b"));
    }
    for (std::size_t i = 0; i < specs.size(); ++i) {
      const std::string field = mode == "coded_single" ? "params.params.pattern" : (i == 0 ? "params.params.pattern_a" : "params.params.pattern_b");
      cv::Mat pat;
      std::string used = specs[i].second;
      try {
        pat = resolve_pattern(used, ctx.cfg, field);
      } catch (const RpcError& e) {
        // The default pair falls back to a circular pair (ratio 1.5) when the bank has none.
        if (e.code() != ErrorCode::not_found || (used != "pair-a" && used != "pair-b")) throw;
        used = i == 0 ? "circular" : "circular-1.5";
        pat = resolve_pattern(used, ctx.cfg, field);
        run.warn("pattern_fallback", "the aperture bank has no " + specs[i].second + "; using " + used);
      }
      if (pat.empty()) pat = disc_pattern(33, 1.0);
      ctx.rig.aperture->upload(static_cast<int>(i), pat);
      apertures[specs[i].first] = {{"id", used}, {"slot", i}, {"pattern", pattern_to_json(pat)}};
      labels.push_back(specs[i].first);
    }
    run.session->meta()["apertures"] = apertures;
  }
  if (p.contains("focus_mm") && ctx.rig.focus) {
    ctx.rig.focus->move_to(p["focus_mm"].get<double>(), ctx.rig.focus->limits().max_speed_mm_s);
    ctx.rig.focus->wait_idle(std::chrono::seconds(30));
  }
  drivers::CameraSettings cs = cam.settings();
  cs.exposure_us = exposure;
  cs.gain_db = gain;
  cs.trigger = drivers::TriggerMode::software;
  cs.frame_rate_hz = std::min(cs.frame_rate_hz, std::min(cam.limits().max_frame_rate_hz, 1e6 / (exposure + 1000.0)));
  cam.configure(cs);
  cam.start(4);
  ctx.state.transition(State::capturing, mode);
  const auto timeout = frame_timeout(exposure, 1.0);
  for (int i = 0; i < n; ++i) {
    run.check_cancel();
    json rec{{"aperture_pattern", nullptr}, {"diffuser_in", false}, {"commanded_position_mm", nullptr},
             {"measured_position_mm", nullptr}};
    if (mode == "diffusion_pair") {
      drivers::Diffuser& d = *ctx.rig.diffuser;
      const bool want_in = i == 1;
      const double settle = p.value("settle_timeout_ms", 10000.0);
      if (d.info().motorised) {
        d.set_inserted(want_in);
        d.wait_settled(std::chrono::milliseconds(static_cast<int>(settle)));
      } else if (d.inserted() != want_in) {
        ctx.state.transition(State::waiting_for_user, want_in ? "place the diffuser" : "remove the diffuser");
        const bool go = ctx.wait_for_user(want_in ? "place the diffuser in front of the scene, then call capture.continue"
                                                  : "remove the diffuser, then call capture.continue");
        if (!go) throw RpcError(ErrorCode::cancelled, "capture aborted while waiting for the user", {});
        d.confirm_manual(want_in);
        ctx.state.transition(State::capturing, "resumed");
      }
      rec["diffuser_in"] = want_in;
    } else {
      ctx.rig.aperture->select(i);
      rec["aperture_pattern"] = labels[static_cast<std::size_t>(i)];
    }
    if (ctx.rig.focus) {
      const auto pos = ctx.rig.focus->position();
      rec["measured_position_mm"] = pos.position_mm;
      rec["focus_distance_m"] = finite_or_null(focus_distance_for_actuator(ctx.cfg, pos.position_mm));
    }
    cam.software_trigger();
    drivers::Frame f = wait_one(cam, timeout);
    ctx.counters.acquired += 1;
    run.save(f, rec);
    ctx.progress(static_cast<double>(i + 1) / n * 0.9, "capturing");
    ctx.events.publish("progress", {{"job", ctx.job_id}, {"kind", "capture"}, {"stage", "capturing"},
                                    {"fraction", static_cast<double>(i + 1) / n}, {"frames_acquired", i + 1},
                                    {"frames_expected", n}});
  }
  cam.stop();
  if (mode == "diffusion_pair" && ctx.rig.diffuser && ctx.rig.diffuser->info().motorised) ctx.rig.diffuser->set_inserted(false);
  return {{"frames_expected", n}, {"frames_saved", run.saved}, {"missing", 0}};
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
  if (!ctx.rig.trigger || !probe.is_object()) return {{"measured", false}, {"why", "the rig profile has no devices.trigger.latency_probe"}};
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
      ctx.events.publish("warning", {{"job", ctx.job_id}, {"code", "trigger_edges_missed"},
                                     {"message", std::to_string(stats.pulses - stats.observed) + " of " +
                                                     std::to_string(stats.pulses) + " strobe edges on '" + in +
                                                     "' were not seen within " + std::to_string(period.count()) + " ms"}});
    return j;
  } catch (const drivers::DeviceError& e) {
    // Lines missing or the controller gone: the capture does not need the figure, so it goes on.
    ctx.events.publish("warning", {{"job", ctx.job_id}, {"code", "trigger_probe_failed"}, {"message", e.what()}});
    return {{"measured", false}, {"why", std::string(e.device()) + ": " + e.what()}};
  }
}

}  // namespace

json run_capture(const CaptureRequest& req, CaptureContext& ctx) {
  ctx.counters.reset_capture();
  const json plan = plan_capture(req, ctx.cfg, ctx.rig, ctx.store.free_mb());
  if (!plan["feasible"].get<bool>()) {
    const auto& first = plan["violations"][0];
    throw RpcError(first["limit"] == "max_frames_per_stack" || first["limit"] == "min_free_disk_mb" ? ErrorCode::limit_exceeded
                                                                                                    : ErrorCode::invalid_params,
                   "the plan is not feasible: " + first["message"].get<std::string>() + " (capture.plan lists every limit)",
                   {{"limit", first["limit"]}, {"violations", plan["violations"]}});
  }
  ctx.state.transition(State::armed, req.mode);
  for (const auto& id : ctx.store.recover_deferred())
    ctx.events.publish("warning", {{"job", ctx.job_id}, {"code", "session_recovered"},
                                   {"message", "session " + id + " (cut off by a full disk) was recovered"}});
  json meta{{"rig", ctx.cfg.rig}, {"plan", plan}, {"params", req.params}};
  Run run{req, ctx, nullptr};
  try {
    run.session = ctx.store.create(req.mode, meta);
  } catch (const SessionError& e) {
    ctx.state.transition(State::idle, "session could not be created");
    throw RpcError(ErrorCode::io_error, e.what(), {{"path", ctx.store.root().string()}});
  } catch (const imageio::ImageIoError& e) {
    ctx.state.transition(State::idle, "session could not be created");
    throw RpcError(ErrorCode::io_error, std::string("cannot create the session: ") + e.what(), {{"path", e.path().string()}});
  }
  ctx.on_session(run.session->id());
  json result;
  json latency;
  // On a full disk the final meta.json cannot be written: the session keeps its partial files and
  // is recovered at the next capture (or start). Returns the error, empty when it was written.
  auto finish = [&](const std::string& status, const std::string& reason) -> std::string {
    try {
      run.session->finish(status, reason, {{"counters", ctx.counters.to_json()}, {"trigger_latency", latency}});
      return {};
    } catch (const imageio::ImageIoError& e) {
      ctx.store.defer_recovery(run.session->id());
      run.warn("session_not_finalised", "session " + run.session->id() + ": " + e.what() +
                                            "; its frames are kept and recovered at the next capture");
      return e.what();
    }
  };
  try {
    latency = probe_trigger_latency(ctx);
    if (ctx.on_trigger_latency) ctx.on_trigger_latency(latency);
    result = req.mode == "sweep" ? run_sweep(run) : run_pair(run);
  } catch (const RpcError& e) {
    park_safely(ctx.rig);
    finish(run.saved > 0 ? "incomplete" : "failed", e.what());
    throw;
  } catch (const drivers::DeviceError& e) {
    park_safely(ctx.rig);
    finish(run.saved > 0 ? "incomplete" : "failed", std::string(e.device()) + ": " + e.what());
    throw device_error(e);
  }
  park_safely(ctx.rig);
  if (const std::string err = finish("complete", ""); !err.empty())
    throw RpcError(ErrorCode::io_error,
                   "all frames were captured but the session could not be finalised: " + err +
                       " (free space; the session is recovered at the next capture)",
                   {{"path", (run.session->dir() / "meta.json").string()}, {"session", run.session->id()}});
  result["trigger_latency"] = latency;
  result["session"] = run.session->id();
  result["path"] = run.session->dir().string();
  result["counters"] = ctx.counters.to_json();
  return result;
}

}  // namespace psfcam::daemon
