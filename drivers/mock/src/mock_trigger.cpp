// Mock trigger io. Unwired outputs are looped back to every unwired input after a configurable
// latency with Gaussian jitter (the latency probe's loop). `wiring` connects lines to the mock
// camera instead, with the cable's latency: an output pulse on `camera_trigger` reaches the
// camera's trigger input, and the camera's exposure-active output raises `camera_strobe`. With a
// mock actuator it also acts as a controller reading the actuator's encoder: position pulses at
// planned positions (sync controller_master).
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <random>
#include <thread>

#include "mock_common.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace psfcam::drivers::mock {

void World::trigger_camera(std::int64_t t_ns) {
  std::lock_guard lk(wiring_m);
  if (camera_trigger_in) camera_trigger_in(t_ns);
}
void World::camera_exposed(std::int64_t t_ns) {
  std::lock_guard lk(wiring_m);
  if (camera_strobe_out) camera_strobe_out(t_ns);
}

namespace {

struct Wiring {
  std::string camera_trigger, camera_strobe;  // line names; empty: not wired
  double trigger_latency_us = 2.0, trigger_jitter_us = 0.5;
  double strobe_latency_us = 3.0, strobe_jitter_us = 0.5;
  double position_latency_us = 5.0;  // encoder compare to pulse edge
  double poll_us = 50.0;             // encoder compare resolution (the mock samples the actuator)
};

class MockTriggerIo final : public TriggerIo {
 public:
  MockTriggerIo(const std::string& name, const nlohmann::json& cfg, std::shared_ptr<World> world)
      : TriggerIo(name), world_(std::move(world)) {
    for (const auto& l : cfg.value("lines", nlohmann::json::array())) {
      lines_.push_back(
          {l.value("name", std::string("line")), l.value("output", true), l.value("active_low", false)});
    }
    loopback_latency_us_ = cfg.value("loopback_latency_us", 35.0);
    loopback_jitter_us_ = cfg.value("loopback_jitter_us", 3.0);
    const auto w = cfg.value("wiring", nlohmann::json::object());
    wiring_.camera_trigger = w.value("camera_trigger", std::string());
    wiring_.camera_strobe = w.value("camera_strobe", std::string());
    wiring_.trigger_latency_us = w.value("trigger_latency_us", wiring_.trigger_latency_us);
    wiring_.trigger_jitter_us = w.value("trigger_jitter_us", wiring_.trigger_jitter_us);
    wiring_.strobe_latency_us = w.value("strobe_latency_us", wiring_.strobe_latency_us);
    wiring_.strobe_jitter_us = w.value("strobe_jitter_us", wiring_.strobe_jitter_us);
    wiring_.position_latency_us = w.value("position_latency_us", wiring_.position_latency_us);
    if (!wiring_.camera_trigger.empty()) find(wiring_.camera_trigger, true);
    if (!wiring_.camera_strobe.empty()) {
      find(wiring_.camera_strobe, false);
      std::lock_guard lk(world_->wiring_m);
      world_->camera_strobe_out = [this](std::int64_t t) { strobe(t); };
    }
  }
  ~MockTriggerIo() override {
    disarm_pulses();
    std::lock_guard lk(world_->wiring_m);
    if (!wiring_.camera_strobe.empty()) world_->camera_strobe_out = nullptr;
  }
  std::string backend() const override { return "mock"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    nlohmann::json lines = nlohmann::json::array();
    for (const auto& l : lines_)
      lines.push_back({{"name", l.name}, {"output", l.output}, {"active_low", l.active_low}});
    return {
        {"backend", "mock"},
        {"model", "simulated trigger lines (wired to the mock camera, other outputs looped back)"},
        {"kind", kind()},
        {"capabilities", {"pulse", "level", "edge_timestamps", "position_pulses"}},
        {"limits", {{"lines", lines}, {"loopback_latency_us", loopback_latency_us_}}},
        {"wiring", {{"camera_trigger", wiring_.camera_trigger}, {"camera_strobe", wiring_.camera_strobe}}},
        {"counters", {{"pulses", pulses_}, {"edges", edges_}}},
        {"connected", connected_}};
  }
  nlohmann::json get() const override { return nlohmann::json::object(); }
  void set(const nlohmann::json& s) override { reject_unknown(name(), s, {}); }
  void connect() override {
    std::lock_guard lk(m_);
    connected_ = true;
  }
  void disconnect() override {
    std::lock_guard lk(m_);
    connected_ = false;
  }
  bool connected() const override {
    std::lock_guard lk(m_);
    return connected_;
  }
  std::vector<TriggerLine> lines() const override { return lines_; }

  std::int64_t pulse(const std::string& line, std::chrono::microseconds width) override {
    find(line, true);
    const std::int64_t t = monotonic_ns();
    std::unique_lock lk(m_);
    require_connected(name(), connected_);
    ++pulses_;
    if (line == wiring_.camera_trigger) {
      const std::int64_t at = t + delay_ns(wiring_.trigger_latency_us, wiring_.trigger_jitter_us);
      lk.unlock();  // the camera's side of the wire takes its own locks (and raises the strobe)
      world_->trigger_camera(at);
      return t;
    }
    for (const auto& in : lines_) {
      if (in.output || in.name == wiring_.camera_strobe) continue;
      const std::int64_t dt = delay_ns(loopback_latency_us_, loopback_jitter_us_);
      pending_.push_back({in.name, true, t + dt});
      pending_.push_back({in.name, false, t + dt + width.count() * 1000});
    }
    cv_.notify_all();
    return t;
  }
  void set_level(const std::string& line, bool) override { find(line, true); }
  std::optional<Edge> wait_edge(const std::string& line, std::chrono::milliseconds timeout) override {
    find(line, false);
    std::unique_lock lk(m_);
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      for (auto it = pending_.begin(); it != pending_.end(); ++it) {
        if (it->line == line && it->timestamp_ns <= monotonic_ns()) {
          Edge e = *it;
          pending_.erase(it);
          ++edges_;
          return e;
        }
      }
      if (cv_.wait_until(
              lk, std::min(deadline, std::chrono::steady_clock::now() + std::chrono::microseconds(200))) ==
              std::cv_status::timeout &&
          std::chrono::steady_clock::now() >= deadline)
        return std::nullopt;
    }
  }

  bool can_pulse_at_positions() const override { return world_->focus != nullptr; }
  void arm_position_pulses(const std::string& line, const std::vector<double>& positions,
                           std::chrono::microseconds width) override;
  std::vector<std::int64_t> emitted_pulses() const override {
    std::lock_guard lk(m_);
    return emitted_;
  }
  void disarm_pulses() override {
    armed_ = false;
    if (watcher_.joinable()) watcher_.join();
  }

 private:
  std::int64_t delay_ns(double latency_us, double jitter_us) {
    std::normal_distribution<double> jitter(0.0, jitter_us);
    return static_cast<std::int64_t>(std::max(0.0, latency_us + (jitter_us > 0 ? jitter(rng_) : 0.0)) * 1e3);
  }
  // The camera's exposure-active output went high at t: the edge reaches the input after the cable.
  void strobe(std::int64_t t) {
    std::lock_guard lk(m_);
    const std::int64_t at = t + delay_ns(wiring_.strobe_latency_us, wiring_.strobe_jitter_us);
    pending_.push_back({wiring_.camera_strobe, true, at});
    while (pending_.size() > 4096) pending_.pop_front();
    cv_.notify_all();
  }
  void watch_positions(std::string line, std::vector<double> positions, std::chrono::microseconds width,
                       std::int64_t t_first, double p_first);
  const TriggerLine& find(const std::string& line, bool output) const {
    for (const auto& l : lines_)
      if (l.name == line) {
        if (l.output != output)
          throw DeviceError(ErrorKind::invalid_setting, name(),
                            "line " + line + " is an " + (l.output ? "output" : "input"), "line");
        return l;
      }
    throw DeviceError(ErrorKind::invalid_setting, name(), "no line named " + line + " in the rig profile",
                      "line");
  }

  mutable std::mutex m_;
  std::condition_variable cv_;
  std::shared_ptr<World> world_;
  std::vector<TriggerLine> lines_;
  std::deque<Edge> pending_;
  Wiring wiring_;
  double loopback_latency_us_, loopback_jitter_us_;
  bool connected_ = true;
  std::uint64_t pulses_ = 0, edges_ = 0;
  std::mt19937 rng_{5};
  std::vector<std::int64_t> emitted_;
  std::atomic<bool> armed_{false};
  std::thread watcher_;
};

void MockTriggerIo::arm_position_pulses(const std::string& line, const std::vector<double>& positions,
                                        std::chrono::microseconds width) {
  find(line, true);
  if (!world_->focus)
    throw DeviceError(ErrorKind::unsupported, name(),
                      "position pulses need the mock focus actuator's encoder");
  disarm_pulses();
  {
    std::lock_guard lk(m_);
    require_connected(name(), connected_);
    emitted_.clear();
  }
  armed_ = true;
  // The first sample is taken here, before the caller commands the ramp: a watcher thread that is
  // scheduled late (a loaded machine) still sees the crossings it missed, in its first interval.
  const std::int64_t t0 = monotonic_ns();
  const double p0 = true_position_at(*world_->focus, t0);
  watcher_ = std::thread(
      [this, line, positions, width, t0, p0] { watch_positions(line, positions, width, t0, p0); });
}

// Samples the actuator every poll_us and emits a pulse at each planned position it crosses, timed
// by interpolating between the two samples around the crossing (an encoder compare unit).
void MockTriggerIo::watch_positions(std::string line, std::vector<double> positions,
                                    std::chrono::microseconds, std::int64_t t_prev, double p_prev) {
  const double dir = positions.size() > 1 && positions.back() < positions.front() ? -1.0 : 1.0;
  std::size_t next = 0;
  while (armed_ && next < positions.size()) {
    std::this_thread::sleep_for(std::chrono::microseconds(static_cast<std::int64_t>(wiring_.poll_us)));
    const std::int64_t t = monotonic_ns();
    const double p = true_position_at(*world_->focus, t);
    while (next < positions.size() && (p - positions[next]) * dir >= 0 &&
           (p_prev - positions[next]) * dir < 0) {
      const double w = (positions[next] - p_prev) / (p - p_prev);
      const auto crossing = t_prev + static_cast<std::int64_t>(w * static_cast<double>(t - t_prev));
      const std::int64_t edge = crossing + static_cast<std::int64_t>(wiring_.position_latency_us * 1e3);
      std::int64_t at;
      {
        std::lock_guard lk(m_);
        emitted_.push_back(edge);
        ++pulses_;
        at = edge + delay_ns(wiring_.trigger_latency_us, wiring_.trigger_jitter_us);
      }
      if (line == wiring_.camera_trigger) world_->trigger_camera(at);
      ++next;
    }
    t_prev = t;
    p_prev = p;
  }
}

}  // namespace

std::unique_ptr<TriggerIo> make_trigger_io(const std::string& name, const nlohmann::json& cfg,
                                           std::shared_ptr<World> world) {
  return std::make_unique<MockTriggerIo>(name, cfg, std::move(world));
}

}  // namespace psfcam::drivers::mock
