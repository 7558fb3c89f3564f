#pragma once
// Pieces the sweep sync strategies share (internal to the daemon).

#include <cstdint>
#include <mutex>
#include <nlohmann/json.hpp>
#include <optional>
#include <vector>

#include "psfcam/daemon/sync/clock_map.hpp"
#include "psfcam/daemon/sync/sweep_sync.hpp"

namespace psfcam::daemon::sync {

// Absolute sleep on CLOCK_MONOTONIC (no drift from the time spent computing the instant).
void sleep_until_ns(std::int64_t t_ns);

// Puts the calling thread under SCHED_FIFO at `priority` (rig.sync.realtime_priority; 0: not
// asked) where the process may; returns {sched_fifo, priority} or {sched_fifo: false, why}.
nlohmann::json try_realtime(int priority);

// SCHED_FIFO for the calling thread while in scope (where permitted), then its policy as before:
// for a short, timed step on a thread that otherwise runs as any other (the ramp command of
// camera_master, issued at a strobe-clock instant).
class RealtimeScope {
 public:
  explicit RealtimeScope(int priority);
  ~RealtimeScope();
  RealtimeScope(const RealtimeScope&) = delete;
  RealtimeScope& operator=(const RealtimeScope&) = delete;
  const nlohmann::json& report() const { return report_; }

 private:
  int policy_ = 0;
  int priority_ = 0;
  bool raised_ = false;
  nlohmann::json report_;
};

// Matches frames to exposure edges on the host clock (trigger instants, controller pulses, strobe
// edges). The first frame is matched to the first edge (collected from before the stream started;
// a first exposure lost shifts every slot by one, which the slot check then shows as off plan);
// later frames by their camera-clock distance from the frames already matched, through a clock map
// fitted on the matched pairs. An edge claimed once stays claimed
// only by the frames of that exposure (a duplicate buffer finds the same edge).
class EdgeMatcher {
 public:
  explicit EdgeMatcher(std::int64_t period_ns) : period_(period_ns), map_(ClockMap::Kind::exact) {}
  void reset(std::int64_t period_ns);
  void add_edge(std::int64_t host_ns);
  void set_edges(std::vector<std::int64_t> host_ns);
  std::size_t edges() const;
  std::vector<std::int64_t> edge_list() const;
  // Index of the frame's edge, or nullopt when none lies within a third of a period.
  std::optional<std::size_t> match(std::int64_t camera_ns, std::int64_t estimate_host_ns);
  std::int64_t edge(std::size_t i) const;
  const ClockMap& map() const { return map_; }
  std::vector<bool> claimed() const;

 private:
  mutable std::mutex m_;
  std::int64_t period_;
  std::vector<std::int64_t> edges_;
  std::vector<bool> claimed_;
  ClockMap map_;
};

class SweepSyncBase : public SweepSync {
 public:
  explicit SweepSyncBase(const SyncConfig& cfg) : cfg_(cfg), arrivals_(ClockMap::Kind::upper_bound) {}
  std::int64_t last_exposure_ns() const override { return timeline_.end(); }
  nlohmann::json report() const override;

 protected:
  // The actuator's command latency plus its run-up: from the command to slot 0's exposure start.
  static std::int64_t lead_ns(const SweepArm& arm);
  // Commands the ramp now; returns the instant the command went out.
  static std::int64_t command_ramp(const SweepArm& arm);
  SweepTimeline timeline_from(const SweepArm& arm, std::int64_t first_start_ns) const;
  // Adds the frame's arrival to the arrival map; returns its estimated exposure start (host).
  std::int64_t arrival_estimate(const drivers::Frame& f);
  // The frame placed on the edge the matcher finds for it (its slot is the edge's index), or left
  // unmatched at its estimated exposure start.
  Placement place_on_edge(EdgeMatcher& matcher, const drivers::Frame& f);
  void warn(const SweepArm& arm, const std::string& code, const std::string& message);
  // Jitter of planned against achieved instants, for the report.
  void note_jitter(double us) { jitter_us_.push_back(us); }

  SyncConfig cfg_;
  ClockMap arrivals_;
  SweepTimeline timeline_;
  std::vector<double> jitter_us_;
  nlohmann::json warnings_ = nlohmann::json::array();
  nlohmann::json extra_ = nlohmann::json::object();  // strategy-specific report entries
  std::string timing_ = "measured";
};

std::unique_ptr<SweepSync> make_free_run(const SyncConfig& cfg);
std::unique_ptr<SweepSync> make_host_trigger(const SyncConfig& cfg);
std::unique_ptr<SweepSync> make_controller_master(const SyncConfig& cfg);
std::unique_ptr<SweepSync> make_camera_master(const SyncConfig& cfg);

}  // namespace psfcam::daemon::sync
