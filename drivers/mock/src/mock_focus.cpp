// Mock focus actuator: trapezoidal kinematics (max speed, max acceleration), command latency,
// travel limits and Gaussian readback noise. Fault: faults.lag_ms (or set {"lag_ms": x}) makes every
// move start that much later than the latency its limits promise (a sluggish stage).
#include <chrono>
#include <cmath>
#include <deque>
#include <mutex>
#include <random>
#include <thread>

#include "mock_common.hpp"
#include "psfcam/drivers/mock/mock.hpp"
#include "psfcam/drivers/mock/trapezoidal_move.hpp"

namespace psfcam::drivers::mock {

using Move = TrapezoidalMove;  // in mm, mm/s and mm/s²

class MockFocusActuator final : public FocusActuator {
 public:
  MockFocusActuator(const std::string& name, const nlohmann::json& cfg) : FocusActuator(name) {
    limits_.min_mm = cfg.value("min_mm", 0.0);
    limits_.max_mm = cfg.value("max_mm", 1.0);
    limits_.max_speed_mm_s = cfg.value("max_speed_mm_s", 10.0);
    limits_.max_accel_mm_s2 = cfg.value("max_accel_mm_s2", 500.0);
    limits_.latency_ms = cfg.value("latency_ms", 1.0);
    limits_.position_noise_mm = cfg.value("position_noise_mm", 0.0);
    limits_.park_mm = cfg.value("park_mm", limits_.min_mm);
    move_.p0 = move_.p1 = limits_.park_mm;
    rng_.seed(cfg.value("seed", 11u));
    lag_ms_ = cfg.value("faults", nlohmann::json::object()).value("lag_ms", 0.0);
  }

  std::string backend() const override { return "mock"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    return {{"backend", "mock"},
            {"model", "simulated actuator (trapezoidal kinematics)"},
            {"kind", kind()},
            {"capabilities", {"move_to", "readback", "stop", "park"}},
            {"limits",
             {{"min_mm", limits_.min_mm},
              {"max_mm", limits_.max_mm},
              {"max_speed_mm_s", limits_.max_speed_mm_s},
              {"max_accel_mm_s2", limits_.max_accel_mm_s2},
              {"latency_ms", limits_.latency_ms},
              {"position_noise_mm", limits_.position_noise_mm},
              {"park_mm", limits_.park_mm}}},
            {"counters", {{"moves", moves_}, {"readbacks", readbacks_}}},
            {"connected", connected_}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return {{"position_mm", move_.at(monotonic_ns())}, {"target_mm", move_.p1}, {"speed_mm_s", move_.v}};
  }
  void set(const nlohmann::json& s) override {
    reject_unknown(name(), s, {"target_mm", "speed_mm_s", "inject_fault", "lag_ms"});
    if (s.contains("lag_ms")) {
      const double lag = number_in(name(), s, "lag_ms", 0, 10000);
      std::lock_guard lk(m_);
      lag_ms_ = lag;
    }
    if (s.contains("inject_fault")) {
      const bool disconnect = fault_disconnects(name(), s);
      std::lock_guard lk(m_);
      connected_ = !disconnect;
      return;
    }
    const double speed = s.contains("speed_mm_s")
                             ? number_in(name(), s, "speed_mm_s", 1e-6, limits_.max_speed_mm_s)
                             : limits_.max_speed_mm_s;
    if (s.contains("target_mm"))
      move_to(number_in(name(), s, "target_mm", limits_.min_mm, limits_.max_mm), speed);
  }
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

  ActuatorLimits limits() const override { return limits_; }

  void move_to(double target_mm, double speed_mm_s) override {
    if (!(target_mm >= limits_.min_mm - 1e-9 && target_mm <= limits_.max_mm + 1e-9))
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "target " + std::to_string(target_mm) + " mm is outside the travel [" +
                            std::to_string(limits_.min_mm) + ", " + std::to_string(limits_.max_mm) + "] mm",
                        "target_mm");
    if (!(speed_mm_s > 0 && speed_mm_s <= limits_.max_speed_mm_s * (1 + 1e-9)))
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "speed " + std::to_string(speed_mm_s) + " mm/s is outside (0, " +
                            std::to_string(limits_.max_speed_mm_s) + "] mm/s",
                        "speed_mm_s");
    std::lock_guard lk(m_);
    require_connected(name(), connected_);
    const std::int64_t now = monotonic_ns();
    Move m;
    m.t0_ns = now + static_cast<std::int64_t>((limits_.latency_ms + lag_ms_) * 1e6);
    m.p0 = move_.at(now);
    m.p1 = target_mm;
    m.v = std::min(speed_mm_s, limits_.max_speed_mm_s);
    m.a = limits_.max_accel_mm_s2;
    replace_move(now, m);
    ++moves_;
  }

  void wait_idle(std::chrono::milliseconds timeout) override {
    const std::int64_t deadline = monotonic_ns() + timeout.count() * 1'000'000;
    for (;;) {
      std::int64_t end;
      {
        std::lock_guard lk(m_);
        require_connected(name(), connected_);
        end = move_.end_ns();
      }
      const std::int64_t now = monotonic_ns();
      if (now >= end) return;
      if (now >= deadline)
        throw DeviceError(ErrorKind::timeout, name(),
                          "move did not finish within " + std::to_string(timeout.count()) + " ms");
      std::this_thread::sleep_for(std::chrono::nanoseconds(std::min<std::int64_t>(end - now, 2'000'000)));
    }
  }

  PositionSample position() override {
    std::lock_guard lk(m_);
    if (!connected_) throw DeviceError(ErrorKind::lost, name(), name() + " does not answer (disconnected)");
    ++readbacks_;
    const std::int64_t now = monotonic_ns();
    std::normal_distribution<double> noise(0.0, limits_.position_noise_mm);
    const double n = limits_.position_noise_mm > 0 ? noise(rng_) : 0.0;
    return {move_.at(now) + n, now, now < move_.end_ns()};
  }
  bool moving() override {
    std::lock_guard lk(m_);
    return monotonic_ns() < move_.end_ns();
  }
  void stop() override {
    std::lock_guard lk(m_);
    const std::int64_t now = monotonic_ns();
    const double p = move_.at(now);
    replace_move(now, Move{now, p, p, limits_.max_speed_mm_s, limits_.max_accel_mm_s2});
  }
  void park() override {
    move_to(limits_.park_mm, limits_.max_speed_mm_s);
    wait_idle(std::chrono::milliseconds(
        static_cast<int>(2000 + 1000 * (limits_.max_mm - limits_.min_mm) / limits_.max_speed_mm_s)));
  }

  // The true position at t, also for a t in the past: the move that was current then. A simulated
  // camera that renders a frame after the stage was re-commanded (a loaded machine), and a bench that
  // checks a finished sweep, see where the stage was during the exposure, not where it is going now.
  double true_at(std::int64_t t_ns) const {
    std::lock_guard lk(m_);
    for (auto it = history_.rbegin(); it != history_.rend(); ++it)
      if (it->first <= t_ns) return it->second.at(t_ns);
    return history_.empty() ? move_.at(t_ns) : history_.front().second.at(t_ns);
  }

 private:
  // Called with m_ held: `m` replaces the current move from the instant `now` it was commanded.
  void replace_move(std::int64_t now, const Move& m) {
    move_ = m;
    history_.emplace_back(now, m);
    while (history_.size() > 64) history_.pop_front();
  }

  mutable std::mutex m_;
  ActuatorLimits limits_;
  Move move_;
  std::deque<std::pair<std::int64_t, Move>> history_;  // (commanded at, move), oldest first
  bool connected_ = true;
  std::uint64_t moves_ = 0, readbacks_ = 0;
  double lag_ms_ = 0;
  std::mt19937 rng_;
};

std::unique_ptr<FocusActuator> make_focus_actuator(const std::string& name, const nlohmann::json& cfg) {
  return std::make_unique<MockFocusActuator>(name, cfg);
}

double true_position_at(const MockFocusActuator& focus, std::int64_t t_ns) { return focus.true_at(t_ns); }

}  // namespace psfcam::drivers::mock

namespace psfcam::drivers::mock {
MockFocusActuator* as_mock(FocusActuator* device) { return dynamic_cast<MockFocusActuator*>(device); }
}  // namespace psfcam::drivers::mock
