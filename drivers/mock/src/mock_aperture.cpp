// Mock LCoS: pattern slots, select() blocks for the switch latency and never switches faster than
// max_rate_hz (the 25 fps limit of §3.4.2). Remembers when each pattern became stable so the mock
// camera renders the pattern that was really shown during an exposure.
#include <chrono>
#include <deque>
#include <mutex>
#include <thread>

#include "mock_common.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace psfcam::drivers::mock {

class MockApertureModulator final : public ApertureModulator {
 public:
  MockApertureModulator(const std::string& name, const nlohmann::json& cfg) : ApertureModulator(name) {
    limits_.width = cfg.value("width", 1024);
    limits_.height = cfg.value("height", 768);
    limits_.slots = cfg.value("slots", 16);
    limits_.fill_factor = cfg.value("fill_factor", 0.92);
    limits_.contrast = cfg.value("contrast", 221.0);
    limits_.max_rate_hz = cfg.value("max_rate_hz", 25.0);
    limits_.switch_latency_ms = cfg.value("switch_latency_ms", 40.0);
    slots_.resize(static_cast<std::size_t>(std::max(1, limits_.slots)));
  }
  std::string backend() const override { return "mock"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    int used = 0;
    for (const auto& s : slots_) used += s.empty() ? 0 : 1;
    return {{"backend", "mock"},
            {"model", "simulated reflective LCoS"},
            {"kind", kind()},
            {"capabilities", {"upload", "select"}},
            {"limits",
             {{"width", limits_.width},
              {"height", limits_.height},
              {"slots", limits_.slots},
              {"fill_factor", limits_.fill_factor},
              {"contrast", limits_.contrast},
              {"max_rate_hz", limits_.max_rate_hz},
              {"switch_latency_ms", limits_.switch_latency_ms}}},
            {"counters", {{"switches", switches_}, {"uploads", uploads_}, {"slots_used", used}}},
            {"connected", connected_}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return {{"selected", selected_}};
  }
  void set(const nlohmann::json& s) override {
    reject_unknown(name(), s, {"selected", "inject_fault"});
    if (s.contains("inject_fault")) {
      const bool disconnect = fault_disconnects(name(), s);
      std::lock_guard lk(m_);
      connected_ = !disconnect;
      return;
    }
    if (s.contains("selected")) select(integer_in(name(), s, "selected", 0, limits_.slots - 1));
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
  ModulatorLimits limits() const override { return limits_; }

  void upload(int slot, const cv::Mat& pattern) override {
    if (slot < 0 || slot >= limits_.slots)
      throw DeviceError(
          ErrorKind::invalid_setting, name(),
          "slot " + std::to_string(slot) + " is outside [0, " + std::to_string(limits_.slots - 1) + "]",
          "slot");
    if (pattern.empty() || pattern.channels() != 1 || pattern.rows != pattern.cols)
      throw DeviceError(ErrorKind::invalid_setting, name(), "pattern must be a non-empty square grey image",
                        "pattern");
    cv::Mat f;
    pattern.convertTo(f, CV_32F);
    double lo, hi;
    cv::minMaxLoc(f, &lo, &hi);
    if (lo < 0 || hi > 1)
      throw DeviceError(ErrorKind::invalid_setting, name(), "pattern transmittance must lie in [0, 1]",
                        "pattern");
    std::lock_guard lk(m_);
    require_connected(name(), connected_);
    slots_[static_cast<std::size_t>(slot)] = f.clone();
    ++uploads_;
  }

  std::int64_t select(int slot) override {
    cv::Mat pattern;
    std::int64_t earliest;
    {
      std::lock_guard lk(m_);
      require_connected(name(), connected_);
      if (slot < 0 || slot >= limits_.slots || slots_[static_cast<std::size_t>(slot)].empty())
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          "slot " + std::to_string(slot) + " holds no pattern", "slot");
      earliest = last_switch_ns_ + static_cast<std::int64_t>(1e9 / limits_.max_rate_hz);
    }
    std::int64_t now = monotonic_ns();
    if (now < earliest) std::this_thread::sleep_for(std::chrono::nanoseconds(earliest - now));
    now = monotonic_ns();
    const std::int64_t stable = now + static_cast<std::int64_t>(limits_.switch_latency_ms * 1e6);
    {
      std::lock_guard lk(m_);
      last_switch_ns_ = now;
      selected_ = slot;
      history_.push_back({stable, slot});
      while (history_.size() > 64) history_.pop_front();
      ++switches_;
    }
    std::this_thread::sleep_for(std::chrono::nanoseconds(stable - monotonic_ns()));
    return stable;
  }
  int selected() const override {
    std::lock_guard lk(m_);
    return selected_;
  }
  cv::Mat pattern(int slot) const override {
    std::lock_guard lk(m_);
    if (slot < 0 || slot >= limits_.slots) return {};
    return slots_[static_cast<std::size_t>(slot)];
  }

  // The pattern in place at t (during a switch the old one is kept: the mock has no mixed state).
  std::pair<cv::Mat, int> at(std::int64_t t_ns) const {
    std::lock_guard lk(m_);
    int slot = -1;
    for (const auto& h : history_)
      if (h.first <= t_ns) slot = h.second;
    if (slot < 0) return {cv::Mat(), -1};
    return {slots_[static_cast<std::size_t>(slot)], slot};
  }

 private:
  mutable std::mutex m_;
  ModulatorLimits limits_;
  std::vector<cv::Mat> slots_;
  std::deque<std::pair<std::int64_t, int>> history_;
  int selected_ = -1;
  std::int64_t last_switch_ns_ = 0;
  bool connected_ = true;
  std::uint64_t switches_ = 0, uploads_ = 0;
};

std::unique_ptr<ApertureModulator> make_aperture_modulator(const std::string& name,
                                                           const nlohmann::json& cfg) {
  return std::make_unique<MockApertureModulator>(name, cfg);
}
std::pair<cv::Mat, int> pattern_at(const MockApertureModulator& aperture, std::int64_t t_ns) {
  return aperture.at(t_ns);
}
MockApertureModulator* as_mock(ApertureModulator* device) {
  return dynamic_cast<MockApertureModulator*>(device);
}

}  // namespace psfcam::drivers::mock
