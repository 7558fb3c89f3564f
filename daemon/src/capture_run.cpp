#include "capture_run.hpp"

#include <cmath>
#include <fstream>
#include <limits>

#include "psfcam/imageio/imageio.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using nlohmann::json;
using Kind = CaptureError::Kind;

void Run::check_cancel() {
  if (ctx.cancel) throw CaptureError(Kind::cancelled, "", "capture aborted");
}

void Run::check_disk() {
  if (ctx.store.free_mb() < ctx.cfg.limits.min_free_disk_mb)
    throw CaptureError(Kind::limit_exceeded, "",
                       "min_free_disk_mb: the data dir has less than " +
                           std::to_string(static_cast<int>(ctx.cfg.limits.min_free_disk_mb)) +
                           " MiB free; capture stopped",
                       {{"limit", "min_free_disk_mb"}});
}

void Run::save(const drivers::Frame& f, json record) {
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
    throw CaptureError(Kind::io_error, "", std::string("saving frame failed: ") + e.what(),
                       {{"path", e.path().string()}});
  }
  ++saved;
  ctx.counters.saved = static_cast<std::uint64_t>(saved);
  json ev = record;
  ev["job"] = ctx.job_id;
  ev["session"] = session->id();
  ctx.events.publish("frame", ev);
}

void Run::warn(const std::string& code, const std::string& message) {
  ctx.events.publish("warning", {{"job", ctx.job_id}, {"code", code}, {"message", message}});
}

void Run::progress(int done, int expected) {
  const double f = static_cast<double>(done) / std::max(1, expected);
  ctx.progress(f * 0.9, "capturing");
  ctx.events.publish("progress", {{"job", ctx.job_id},
                                  {"kind", "capture"},
                                  {"stage", "capturing"},
                                  {"fraction", f},
                                  {"frames_acquired", done},
                                  {"frames_expected", expected}});
}

std::chrono::milliseconds frame_timeout(double exposure_us, double frame_rate_hz) {
  return std::chrono::milliseconds(
      std::max(3000, static_cast<int>(exposure_us * 1e-3 + 2000.0 / frame_rate_hz + 250)));
}

drivers::Frame wait_one(drivers::Camera& cam, std::chrono::milliseconds timeout) {
  auto f = cam.wait_frame(timeout);
  if (!f)
    throw CaptureError(Kind::device_error, "",
                       cam.name() + ": no frame within " + std::to_string(timeout.count()) + " ms",
                       {{"device", cam.name()}, {"kind", "timeout"}});
  return std::move(*f);
}

sync::SyncConfig sync_config(const CaptureRequest& req, const config::DaemonConfig& cfg) {
  std::optional<std::string> chosen;
  if (req.params.contains("sync") && req.params["sync"].is_string())
    chosen = req.params["sync"].get<std::string>();
  sync::SyncConfig c = sync::SyncConfig::from_rig(cfg.rig, chosen);
  if (req.mode != "sweep") {
    // A pair's exposures are single frames at rest, each after its pattern or diffuser settled:
    // the host triggers them (software) once the device reports it ready.
    c.strategy = sync::Strategy::host_trigger;
    c.host_trigger_via = "software";
  }
  return c;
}

std::optional<std::pair<std::string, std::string>> bank_pair(const config::DaemonConfig& cfg, double sigma) {
  const fs::path index = aperture_bank(cfg) / "index.json";
  std::ifstream in(index);
  if (!in) return std::nullopt;
  const json j = json::parse(in, nullptr, false);
  if (j.is_discarded() || !j.contains("pairs") || !j["pairs"].is_array()) return std::nullopt;
  std::optional<std::pair<std::string, std::string>> best;
  double best_d = std::numeric_limits<double>::infinity();
  for (const auto& p : j["pairs"]) {
    if (!p.is_object() || !p.value("a", json()).is_string() || !p.value("b", json()).is_string()) continue;
    const double s = p.value("sigma", 0.005);
    const double d = s > 0 && sigma > 0 ? std::abs(std::log(s / sigma)) : 0.0;
    if (d >= best_d) continue;
    best_d = d;
    best = std::make_pair(fs::path(p["a"].get<std::string>()).stem().string(),
                          fs::path(p["b"].get<std::string>()).stem().string());
  }
  return best;
}

std::string pair_pattern_spec(const CaptureRequest& req, const config::DaemonConfig& cfg, bool second) {
  const std::string key = second ? "pattern_b" : "pattern_a";
  const std::string given = req.params.value(key, "auto");
  if (given != "auto") return given;
  const auto pair = bank_pair(cfg, sigma_for_gain(cfg.rig, req.params.value("gain_db", 0.0)));
  if (pair) return second ? pair->second : pair->first;
  return second ? "circular-1.5" : "circular";  // no optimised pair in the bank: run_pair_capture warns
}

std::int64_t commit_pattern(drivers::ApertureModulator& mod, int index, int slot, const std::string& label,
                            double settle_ms, sync::PatternLog& log) {
  const std::int64_t stable = mod.select(index);
  const std::int64_t ready = stable + static_cast<std::int64_t>(settle_ms * 1e6);
  log.add({slot, label, stable - static_cast<std::int64_t>(mod.limits().switch_latency_ms * 1e6), ready});
  return ready;
}

}  // namespace psfcam::daemon
