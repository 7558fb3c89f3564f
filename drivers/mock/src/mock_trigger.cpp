// Mock trigger io: output pulses are looped back to every input line after a configurable
// latency with Gaussian jitter, so the sequencer's latency measurement has something to measure.
#include <chrono>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <random>
#include <thread>

#include "mock_common.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace psfcam::drivers::mock {
namespace {

class MockTriggerIo final : public TriggerIo {
 public:
  MockTriggerIo(const std::string& name, const nlohmann::json& cfg) : TriggerIo(name) {
    for (const auto& l : cfg.value("lines", nlohmann::json::array())) {
      lines_.push_back({l.value("name", std::string("line")), l.value("output", true), l.value("active_low", false)});
    }
    loopback_latency_us_ = cfg.value("loopback_latency_us", 35.0);
    loopback_jitter_us_ = cfg.value("loopback_jitter_us", 3.0);
  }
  std::string backend() const override { return "mock"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    nlohmann::json lines = nlohmann::json::array();
    for (const auto& l : lines_) lines.push_back({{"name", l.name}, {"output", l.output}, {"active_low", l.active_low}});
    return {{"backend", "mock"}, {"model", "simulated trigger lines (outputs looped back to inputs)"},
            {"kind", kind()}, {"capabilities", {"pulse", "level", "edge_timestamps"}},
            {"limits", {{"lines", lines}, {"loopback_latency_us", loopback_latency_us_}}},
            {"counters", {{"pulses", pulses_}, {"edges", edges_}}}, {"connected", connected_}};
  }
  nlohmann::json get() const override { return nlohmann::json::object(); }
  void set(const nlohmann::json& s) override { reject_unknown(name(), s, {}); }
  void connect() override { std::lock_guard lk(m_); connected_ = true; }
  void disconnect() override { std::lock_guard lk(m_); connected_ = false; }
  bool connected() const override { std::lock_guard lk(m_); return connected_; }
  std::vector<TriggerLine> lines() const override { return lines_; }

  std::int64_t pulse(const std::string& line, std::chrono::microseconds width) override {
    const TriggerLine& l = find(line, true);
    (void)l;
    const std::int64_t t = monotonic_ns();
    std::lock_guard lk(m_);
    require_connected(name(), connected_);
    ++pulses_;
    std::normal_distribution<double> jitter(0.0, loopback_jitter_us_);
    for (const auto& in : lines_) {
      if (in.output) continue;
      const auto dt = static_cast<std::int64_t>((loopback_latency_us_ + jitter(rng_)) * 1e3);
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
      if (cv_.wait_until(lk, std::min(deadline, std::chrono::steady_clock::now() + std::chrono::microseconds(200))) ==
              std::cv_status::timeout &&
          std::chrono::steady_clock::now() >= deadline)
        return std::nullopt;
    }
  }

 private:
  const TriggerLine& find(const std::string& line, bool output) const {
    for (const auto& l : lines_)
      if (l.name == line) {
        if (l.output != output)
          throw DeviceError(ErrorKind::invalid_setting, name(),
                            "line " + line + " is an " + (l.output ? "output" : "input"), "line");
        return l;
      }
    throw DeviceError(ErrorKind::invalid_setting, name(), "no line named " + line + " in the rig profile", "line");
  }

  mutable std::mutex m_;
  std::condition_variable cv_;
  std::vector<TriggerLine> lines_;
  std::deque<Edge> pending_;
  double loopback_latency_us_, loopback_jitter_us_;
  bool connected_ = true;
  std::uint64_t pulses_ = 0, edges_ = 0;
  std::mt19937 rng_{5};
};

}  // namespace

std::unique_ptr<TriggerIo> make_trigger_io(const std::string& name, const nlohmann::json& cfg) {
  return std::make_unique<MockTriggerIo>(name, cfg);
}

}  // namespace psfcam::drivers::mock
