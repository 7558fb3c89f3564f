#include "sim_gpio_chip.hpp"

#if defined(PSFCAM_HAVE_GPIOD)
#include <condition_variable>
#include <deque>
#include <map>
#include <mutex>
#include <stdexcept>
#include <system_error>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {
namespace {

constexpr int kNotWired = -1;

class SimGpioChip final : public gpiod::GpioChip {
 public:
  SimGpioChip(const nlohmann::json& cfg, std::shared_ptr<mock::World> world) : world_(std::move(world)) {
    const nlohmann::json w = cfg.value("sim_wiring", nlohmann::json::object());
    trigger_offset_ = w.value("camera_trigger", kNotWired);
    strobe_offset_ = w.value("camera_strobe", kNotWired);
    trigger_latency_ns_ = static_cast<std::int64_t>(w.value("trigger_latency_us", 2.0) * 1e3);
    strobe_latency_ns_ = static_cast<std::int64_t>(w.value("strobe_latency_us", 3.0) * 1e3);
    loopback_latency_ns_ = static_cast<std::int64_t>(w.value("loopback_latency_us", 35.0) * 1e3);
  }
  ~SimGpioChip() override { close(); }

  void open(const std::string&) override {
    std::lock_guard lk(m_);
    open_ = true;
  }
  // The wire's lock is never taken under the chip's: the camera raises the strobe holding the
  // wire's lock, and strobe() then takes the chip's.
  void close() override {
    bool installed = false;
    {
      std::lock_guard lk(m_);
      installed = strobe_installed_;
      strobe_installed_ = false;
      open_ = false;
      levels_.clear();
    }
    if (installed) {
      std::lock_guard wl(world_->wiring_m);
      world_->camera_strobe_out = nullptr;
    }
  }
  std::string label() const override { return "simulated gpiochip (mock camera wiring)"; }

  void request_output(unsigned offset, const std::string&, bool) override {
    std::lock_guard lk(m_);
    require_open();
    levels_[offset] = false;
  }
  void request_edges(unsigned offset, const std::string&, bool) override {
    bool install = false;
    {
      std::lock_guard lk(m_);
      require_open();
      edges_[offset];
      install = static_cast<int>(offset) == strobe_offset_ && !strobe_installed_;
      strobe_installed_ = strobe_installed_ || install;
    }
    if (install) {
      std::lock_guard wl(world_->wiring_m);
      world_->camera_strobe_out = [this](std::int64_t t) { strobe(t); };
    }
  }
  void set_value(unsigned offset, bool active) override {
    bool rising = false;
    {
      std::lock_guard lk(m_);
      require_open();
      rising = active && !levels_[offset];
      levels_[offset] = active;
    }
    if (!rising) return;
    const std::int64_t now = monotonic_ns();
    // The camera's side of the wire takes its own locks (and raises the strobe).
    if (static_cast<int>(offset) == trigger_offset_) {
      world_->trigger_camera(now + trigger_latency_ns_);
      return;
    }
    // Any other output is looped back to every input not wired to the camera (the latency probe's
    // loop).
    std::lock_guard lk(m_);
    for (auto& [in, queue] : edges_)
      if (static_cast<int>(in) != strobe_offset_) queue.push_back({true, now + loopback_latency_ns_});
    cv_.notify_all();
  }
  std::optional<gpiod::GpioEdge> wait_edge(unsigned offset, std::chrono::nanoseconds timeout) override {
    std::unique_lock lk(m_);
    require_open();
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    auto& queue = edges_[offset];
    for (;;) {
      // An edge is seen once the wire has carried it (its stamp is not in the future).
      if (!queue.empty() && queue.front().timestamp_ns <= monotonic_ns()) {
        const gpiod::GpioEdge e = queue.front();
        queue.pop_front();
        return e;
      }
      const auto step = std::chrono::steady_clock::now() + std::chrono::microseconds(200);
      if (cv_.wait_until(lk, std::min(deadline, step)) == std::cv_status::timeout &&
          std::chrono::steady_clock::now() >= deadline)
        return std::nullopt;
    }
  }

 private:
  void require_open() const {
    if (!open_) throw std::system_error(ENODEV, std::generic_category(), "simulated chip not open");
  }
  void strobe(std::int64_t t) {
    std::lock_guard lk(m_);
    auto& queue = edges_[static_cast<unsigned>(strobe_offset_)];
    queue.push_back({true, t + strobe_latency_ns_});
    while (queue.size() > 4096) queue.pop_front();
    cv_.notify_all();
  }

  std::shared_ptr<mock::World> world_;
  mutable std::mutex m_;
  std::condition_variable cv_;
  bool open_ = false, strobe_installed_ = false;
  int trigger_offset_ = kNotWired, strobe_offset_ = kNotWired;
  std::int64_t trigger_latency_ns_ = 0, strobe_latency_ns_ = 0, loopback_latency_ns_ = 0;
  std::map<unsigned, bool> levels_;
  std::map<unsigned, std::deque<gpiod::GpioEdge>> edges_;
};

}  // namespace

std::unique_ptr<gpiod::GpioChip> make_sim_gpio_chip(const nlohmann::json& cfg,
                                                    std::shared_ptr<mock::World> world) {
  return std::make_unique<SimGpioChip>(cfg, std::move(world));
}

}  // namespace psfcam::drivers
#endif
