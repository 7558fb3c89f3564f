#include "sweep_sync_common.hpp"

#include <pthread.h>
#include <sched.h>
#include <time.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>

namespace psfcam::daemon::sync {
using nlohmann::json;

int SweepTimeline::nearest(std::int64_t t) const {
  return static_cast<int>(
      std::llround(static_cast<double>(t - first_start_ns) / static_cast<double>(period_ns)));
}

double percentile_abs(std::vector<double> x, double p) {
  if (x.empty()) return std::numeric_limits<double>::quiet_NaN();
  for (double& v : x) v = std::abs(v);
  std::sort(x.begin(), x.end());
  const double r = p / 100.0 * static_cast<double>(x.size() - 1);
  const auto lo = static_cast<std::size_t>(std::floor(r));
  const auto hi = std::min(lo + 1, x.size() - 1);
  return x[lo] + (r - static_cast<double>(lo)) * (x[hi] - x[lo]);
}

void sleep_until_ns(std::int64_t t_ns) {
  timespec ts{static_cast<time_t>(t_ns / 1'000'000'000), static_cast<long>(t_ns % 1'000'000'000)};
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {
  }
}

nlohmann::json try_realtime(int priority) {
  if (priority <= 0) return {{"sched_fifo", false}, {"why", "rig.sync.realtime_priority is 0"}};
  sched_param sp{};
  sp.sched_priority = priority;
  const int rc = pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
  if (rc == 0) return {{"sched_fifo", true}, {"priority", priority}};
  return {{"sched_fifo", false}, {"why", std::string("SCHED_FIFO not permitted: ") + std::strerror(rc)}};
}

RealtimeScope::RealtimeScope(int priority) {
  sched_param old{};
  if (pthread_getschedparam(pthread_self(), &policy_, &old) == 0) {
    priority_ = old.sched_priority;
    report_ = try_realtime(priority);
    raised_ = report_.value("sched_fifo", false);
  } else {
    report_ = {{"sched_fifo", false}, {"why", "the thread's policy could not be read"}};
  }
}

RealtimeScope::~RealtimeScope() {
  if (!raised_) return;
  sched_param old{};
  old.sched_priority = priority_;
  pthread_setschedparam(pthread_self(), policy_, &old);
}

// ---- EdgeMatcher -------------------------------------------------------------------------------

void EdgeMatcher::reset(std::int64_t period_ns) {
  std::lock_guard lk(m_);
  period_ = period_ns;
  edges_.clear();
  claimed_.clear();
  map_ = ClockMap(ClockMap::Kind::exact);
}

void EdgeMatcher::add_edge(std::int64_t host_ns) {
  std::lock_guard lk(m_);
  edges_.push_back(host_ns);
  claimed_.push_back(false);
}

void EdgeMatcher::set_edges(std::vector<std::int64_t> host_ns) {
  std::lock_guard lk(m_);
  claimed_.resize(host_ns.size(), false);
  edges_ = std::move(host_ns);
}

std::size_t EdgeMatcher::edges() const {
  std::lock_guard lk(m_);
  return edges_.size();
}

std::vector<std::int64_t> EdgeMatcher::edge_list() const {
  std::lock_guard lk(m_);
  return edges_;
}

std::int64_t EdgeMatcher::edge(std::size_t i) const {
  std::lock_guard lk(m_);
  return edges_.at(i);
}

std::vector<bool> EdgeMatcher::claimed() const {
  std::lock_guard lk(m_);
  return claimed_;
}

std::optional<std::size_t> EdgeMatcher::match(std::int64_t camera_ns, std::int64_t estimate_host_ns) {
  std::lock_guard lk(m_);
  if (edges_.empty()) return std::nullopt;
  std::optional<std::size_t> best;
  if (!map_.ready()) {
    // The first frame of the stream belongs to the first edge (the edges are collected from before
    // the stream starts), provided that edge is not after the frame's estimate, which errs late
    // only. Taking the latest edge before the estimate would pick the next exposure whenever the
    // frame took longer than a period to arrive.
    if (edges_.front() <= estimate_host_ns + 200'000) best = 0;
  } else {
    const std::int64_t predicted = map_.to_host(camera_ns);
    std::int64_t best_d = period_ / 3;
    for (std::size_t i = 0; i < edges_.size(); ++i) {
      const std::int64_t d = std::abs(edges_[i] - predicted);
      if (d <= best_d) {
        best_d = d;
        best = i;
      }
    }
  }
  if (!best) return std::nullopt;
  if (!claimed_[*best]) map_.add(camera_ns, edges_[*best]);
  claimed_[*best] = true;
  return best;
}

// ---- SweepSyncBase -----------------------------------------------------------------------------

std::int64_t SweepSyncBase::lead_ns(const SweepArm& arm) {
  return static_cast<std::int64_t>((arm.focus.limits().latency_ms * 1e-3 + arm.run_up_s) * 1e9);
}

std::int64_t SweepSyncBase::command_ramp(const SweepArm& arm) {
  const std::int64_t t = drivers::monotonic_ns();
  arm.focus.move_to(arm.run_out_end_mm, arm.speed_mm_s);
  return t;
}

SweepTimeline SweepSyncBase::timeline_from(const SweepArm& arm, std::int64_t first_start_ns) const {
  SweepTimeline t;
  t.first_start_ns = first_start_ns;
  t.period_ns = static_cast<std::int64_t>(1e9 / arm.frame_rate_hz);
  t.exposure_ns = static_cast<std::int64_t>(arm.exposure_us * 1e3);
  t.slots = arm.slots;
  return t;
}

std::int64_t SweepSyncBase::arrival_estimate(const drivers::Frame& f) {
  const auto exposure_ns = static_cast<std::int64_t>(f.exposure_us * 1e3);
  arrivals_.add(f.sensor_timestamp_ns + exposure_ns, f.host_monotonic_ns);
  return arrivals_.to_host(f.sensor_timestamp_ns);
}

Placement SweepSyncBase::place_on_edge(EdgeMatcher& matcher, const drivers::Frame& f) {
  const std::int64_t estimate = arrival_estimate(f);
  const auto i = matcher.match(f.sensor_timestamp_ns, estimate);
  Placement p;
  p.matched = i.has_value();
  p.slot = i ? static_cast<int>(*i) : -1;
  p.exposure_start_ns = i ? matcher.edge(*i) : estimate;
  return p;
}

void SweepSyncBase::warn(const SweepArm& arm, const std::string& code, const std::string& message) {
  warnings_.push_back({{"code", code}, {"message", message}});
  if (arm.warn) arm.warn(code, message);
}

json SweepSyncBase::report() const {
  json j{{"strategy", to_string(strategy())},
         {"timing", timing_},
         {"config", cfg_.to_json()},
         {"arrival_clock_map", arrivals_.to_json()},
         {"warnings", warnings_}};
  if (!jitter_us_.empty())
    j["trigger_jitter_us"] = {{"count", jitter_us_.size()},
                              {"p50", percentile_abs(jitter_us_, 50)},
                              {"p99", percentile_abs(jitter_us_, 99)},
                              {"max", percentile_abs(jitter_us_, 100)}};
  j.update(extra_);
  return j;
}

std::unique_ptr<SweepSync> make_sweep_sync(const SyncConfig& cfg) {
  switch (cfg.strategy) {
    case Strategy::controller_master:
      return make_controller_master(cfg);
    case Strategy::camera_master:
      return make_camera_master(cfg);
    case Strategy::host_trigger:
      return make_host_trigger(cfg);
    case Strategy::free_run:
      return make_free_run(cfg);
  }
  return make_free_run(cfg);
}

}  // namespace psfcam::daemon::sync
