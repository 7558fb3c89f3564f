#pragma once
// A sweep with aperture patterns (params.apertures, a "coded sweep"): the listed patterns are
// uploaded to the modulator's slots 0.., slot k of the sweep shows pattern k mod m, and each change
// is committed as soon as the previous exposure ends, so that it is stable and settled before the
// next exposure starts. A thread of its own does the switching on the sweep's timeline, whichever
// strategy times the exposures; every commit is logged and each frame's pattern is read from that
// log (sync::PatternLog), so a switch that overlaps an exposure is caught by the slot check.

#include <atomic>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "capture_run.hpp"
#include "psfcam/daemon/sync/pattern_log.hpp"
#include "psfcam/daemon/sync/sweep_sync.hpp"

namespace psfcam::daemon {

class SweepPatterns {
 public:
  // nullptr when the request lists no apertures. Checks the list and that the modulator can switch
  // between exposures (CaptureError naming params.params.apertures), uploads the patterns, records
  // them in meta.json and shows the first one.
  // The switching thread runs under SCHED_FIFO where the rig's sync.realtime_priority allows, as
  // host_trigger's trigger thread does.
  static std::unique_ptr<SweepPatterns> open(Run& run, const SweepInputs& in, const sync::SyncConfig& sc);
  ~SweepPatterns();

  // The label slot `slot` needs.
  const std::string& planned(int slot) const;
  // Switches pattern by pattern on the sweep's timeline until stop().
  void start(const sync::SweepTimeline& timeline);
  void stop();
  // The label shown during an exposure ("a→b" when a switch overlapped it).
  std::string shown(std::int64_t start_ns, std::int64_t end_ns) const {
    return log_.during(start_ns, end_ns);
  }
  // The commits, and the first error of the switching thread (empty: none).
  nlohmann::json report() const;

 private:
  SweepPatterns(drivers::ApertureModulator& modulator, std::vector<std::string> labels, double settle_ms);
  std::int64_t commit(int slot);  // the ready instant
  void switch_all(sync::SweepTimeline timeline);

  drivers::ApertureModulator& modulator_;
  std::vector<std::string> labels_;
  double settle_ms_;
  sync::PatternLog log_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
  int realtime_priority_ = 0;
  std::string error_;        // written by the thread, read after join
  nlohmann::json realtime_;  // likewise
};

// A coded sweep of two or more patterns (params.apertures) at this frame rate: without a given
// exposure_us, `exposure_us` is shortened to leave the switch its time; a given one that leaves no
// time, or a frame rate the modulator cannot switch at, is refused naming params.params.apertures
// (capture.plan and capture.start, before anything moves). Nothing for any other request.
void coded_sweep_timing(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                        double frame_rate_hz, double& exposure_us);

// The longest exposure (us) that leaves the modulator time to switch between two exposures at this
// frame rate: the period less the switch latency, the settle time and 1 ms (half a millisecond
// after the previous exposure and before the next, for a trigger or a thread that wakes late).
double longest_coded_exposure_us(double frame_rate_hz, const drivers::ModulatorLimits& limits,
                                 double settle_ms);

}  // namespace psfcam::daemon
