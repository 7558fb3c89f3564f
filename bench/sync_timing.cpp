// Sweep timing per sync strategy on the simulated voice-coil rig (config/rigs/sim-voicecoil.json,
// its simulated wiring and latencies): runs sweeps through the daemon's sequencer and compares
// what it recorded with the simulator's ground truth (the mock camera's exposure instants and the
// mock actuator's exact position).
//   trigger→exposure: true exposure start − the edge that started it (controller pulse, host
//                     trigger, or for camera_master the strobe edge after it); p50, p99 and the
//                     jitter (p99 of the deviation from the median)
//   position error:   true mid-exposure position − planned, in frame steps (p50, p99, max)
//   missed slots:     slots that failed the daemon's own check, quiet and with the other core busy
// usage: sync_timing [sweeps per strategy, default 3]
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <thread>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/sequencer.hpp"
#include "psfcam/daemon/sync/sweep_sync.hpp"
#include "psfcam/drivers/factory.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace fs = std::filesystem;
using nlohmann::json;
using namespace psfcam;

namespace {

struct Figures {
  std::vector<double> latency_us, position_steps;
  int slots = 0, failed = 0;
};

json small_rig() {
  std::ifstream in(fs::path(PSFCAM_SOURCE_DIR) / "config/rigs/sim-voicecoil.json");
  json rig = json::parse(in);
  rig["optics"]["width"] = 160;
  rig["optics"]["height"] = 128;
  rig["devices"]["camera"]["max_width"] = 160;
  rig["devices"]["camera"]["max_height"] = 128;
  rig["scene"] = {{"name", "plane"}, {"seed", 1}};
  rig["devices"]["trigger"].erase("latency_probe");
  return rig;
}

// One sweep; adds its figures.
void sweep(const std::string& strategy, config::DaemonConfig& cfg, drivers::Rig& rig,
           daemon::SessionStore& store, Figures& out) {
  daemon::StateMachine state;
  daemon::EventBus events;
  daemon::Counters counters;
  std::atomic<bool> cancel{false};
  daemon::CaptureContext ctx{cfg,
                             rig,
                             state,
                             store,
                             events,
                             counters,
                             "bench",
                             cancel,
                             [](double, const std::string&) {},
                             [](const std::string&) {},
                             [](const std::string&) { return true; },
                             nullptr,
                             nullptr};
  const auto req = daemon::parse_capture_request(
      {{"mode", "sweep"},
       {"process", false},
       {"params", {{"z_min_m", 0.4}, {"frame_rate_hz", 120}, {"sync", strategy}}}});
  json result;
  try {
    result = daemon::run_capture(req, ctx);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: %s\n", strategy.c_str(), e.what());
    return;
  }
  std::ifstream in(fs::path(result["path"].get<std::string>()) / "meta.json");
  const json meta = json::parse(in);
  const json& sc = meta["sync"]["config"];
  auto* focus = drivers::mock::as_mock(rig.focus.get());
  const double step = std::abs(meta["plan"]["derived"]["actuator_speed_mm_s"].get<double>()) / 120.0;
  std::map<std::uint64_t, std::int64_t> true_start;  // sequence → mock sensor timestamp (the host clock)
  for (const auto& f : meta["frames"]) true_start[f["sequence"]] = f["sensor_timestamp_ns"];
  for (const auto& s : meta["slots"]) {
    ++out.slots;
    if (!s["ok"].get<bool>()) ++out.failed;
    if (!s.contains("sequence") || !true_start.count(s["sequence"])) continue;
    const std::int64_t t0 = true_start[s["sequence"]];
    const double exp_ns = meta["plan"]["derived"]["exposure_us"].get<double>() * 1e3;
    const double truth = drivers::mock::true_position_at(*focus, t0 + static_cast<std::int64_t>(exp_ns / 2));
    out.position_steps.push_back((truth - s["commanded_mm"].get<double>()) / step);
    const double recorded = s["exposure_start_ns"].get<double>();
    if (strategy == "camera_master")
      out.latency_us.push_back((recorded + sc["strobe_latency_us"].get<double>() * 1e3 - t0) * 1e-3);
    else if (strategy != "free_run")
      out.latency_us.push_back((t0 - (recorded - sc["trigger_latency_us"].get<double>() * 1e3)) * 1e-3);
    else
      out.latency_us.push_back((recorded - t0) * 1e-3);  // the estimate's error
  }
}

double pct(std::vector<double> v, double p) { return daemon::sync::percentile_abs(std::move(v), p); }

double jitter_p99(std::vector<double> v) {
  if (v.empty()) return NAN;
  std::vector<double> s = v;
  std::sort(s.begin(), s.end());
  const double median = s[s.size() / 2];
  for (double& x : v) x -= median;
  return pct(v, 99);
}

}  // namespace

int main(int argc, char** argv) {
  const int repeats = argc > 1 ? std::max(1, std::atoi(argv[1])) : 3;
  const fs::path tmp = fs::temp_directory_path() / ("psfcam-sync-bench-" + std::to_string(::getpid()));
  config::DaemonConfig cfg;
  cfg.rig = config::validate_rig(small_rig());
  cfg.data_dir = tmp;
  cfg.run_pipeline_after_capture = false;
  cfg.limits.min_free_disk_mb = 0;
  drivers::Rig rig = drivers::make_rig(cfg.rig);
  daemon::SessionStore store(tmp);
  std::printf("## sync timing (sim-voicecoil, 120 fps, %d sweeps per strategy, %u cores)\n\n", repeats,
              std::thread::hardware_concurrency());
  std::printf(
      "| strategy | trigger→exposure p50 us | p99 us | jitter p99 us | position error p50 steps | p99 | max "
      "| failed slots quiet | failed slots, other core busy |\n|---|---|---|---|---|---|---|---|---|\n");
  for (const std::string s : {"controller_master", "camera_master", "host_trigger", "free_run"}) {
    Figures quiet, loaded;
    for (int i = 0; i < repeats; ++i) sweep(s, cfg, rig, store, quiet);
    std::atomic<bool> stop{false};
    std::thread load([&stop] {
      volatile double x = 1;
      while (!stop) x = x * 1.0000001 + 1e-9;
    });
    for (int i = 0; i < repeats; ++i) sweep(s, cfg, rig, store, loaded);
    stop = true;
    load.join();
    std::printf("| %s | %.1f | %.1f | %.1f | %.3f | %.3f | %.3f | %d / %d | %d / %d |\n", s.c_str(),
                pct(quiet.latency_us, 50), pct(quiet.latency_us, 99), jitter_p99(quiet.latency_us),
                pct(quiet.position_steps, 50), pct(quiet.position_steps, 99), pct(quiet.position_steps, 100),
                quiet.failed, quiet.slots, loaded.failed, loaded.slots);
    std::fflush(stdout);
  }
  std::printf(
      "\nfree_run's trigger→exposure column is the error of its estimated exposure start (no trigger).\n");
  std::error_code ec;
  fs::remove_all(tmp, ec);
  return 0;
}
