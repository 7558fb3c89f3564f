#pragma once
// What the capture modes' run functions share inside the daemon: the running capture (session,
// counters, events) and small helpers. Not part of the daemon's public headers.

#include <chrono>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <utility>

#include "psfcam/daemon/errors.hpp"
#include "psfcam/daemon/pattern_files.hpp"
#include "psfcam/daemon/sequencer.hpp"
#include "psfcam/daemon/sync/pattern_log.hpp"
#include "psfcam/daemon/sync/sync_config.hpp"
#include "psfcam/optics/sweep_plan.hpp"

namespace psfcam::daemon {

struct Run {
  const CaptureRequest& req;
  CaptureContext& ctx;
  std::unique_ptr<SessionWriter> session;
  int saved = 0;
  // Written into meta.json when the session is finished, whatever the outcome: the sync report
  // and the per-slot verification.
  nlohmann::json meta_extra = nlohmann::json::object();
  // Set when the capture ran to its end but not every slot passed: the session is incomplete.
  std::string incomplete_reason;

  void check_cancel();
  void check_disk();
  void save(const drivers::Frame& f, nlohmann::json record);
  void warn(const std::string& code, const std::string& message);
  void progress(int done, int expected);
};

// The sweep as planned (sequencer's sweep_setup).
struct SweepInputs {
  optics::SweepPlan plan;
  double frame_rate_hz = 0, exposure_us = 0, gain_db = 0;
  double mm_per_unit = 1.0;
};

nlohmann::json run_sweep_capture(Run& run, const SweepInputs& in);
nlohmann::json run_pair_capture(Run& run);

// Exposure plus two frame periods, and never under 3 s: a camera silent that long has stalled (a
// simulated camera rendering a state it has not prepared can take a second or two per frame).
std::chrono::milliseconds frame_timeout(double exposure_us, double frame_rate_hz);
drivers::Frame wait_one(drivers::Camera& cam, std::chrono::milliseconds timeout);
nlohmann::json finite_or_null(double x);
double focus_distance_for_actuator(const config::DaemonConfig& cfg, double actuator_mm);
// The sync configuration of this capture: the rig profile's, or params.sync when given.
sync::SyncConfig sync_config(const CaptureRequest& req, const config::DaemonConfig& cfg);

// The bank's optimised pair (index.json "pairs", the entry nearest the noise level σ on a log
// scale) as pattern ids; nullopt when the bank has none.
std::optional<std::pair<std::string, std::string>> bank_pair(const config::DaemonConfig& cfg, double sigma);
// A mode's pattern parameter: "auto" resolves to the bank's pattern for the noise level.
std::string pair_pattern_spec(const CaptureRequest& req, const config::DaemonConfig& cfg, bool second);
std::string bank_pattern_for_sigma(const config::DaemonConfig& cfg, double sigma);

// Shows the modulator's slot `index` for the capture's slot `slot` and logs the commit (switch
// start, and the instant it is stable plus `settle_ms`); returns that ready instant.
std::int64_t commit_pattern(drivers::ApertureModulator& mod, int index, int slot, const std::string& label,
                            double settle_ms, sync::PatternLog& log);

}  // namespace psfcam::daemon
