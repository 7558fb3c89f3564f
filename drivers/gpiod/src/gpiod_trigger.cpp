// GPIO trigger io: pulses with host timestamps of the leading edge, inputs with kernel edge
// timestamps. A pulse is timed on the host (sleep, then spin for the last tens of µs), so its width
// is accurate to the scheduling jitter of this machine; describe() reports the widths achieved.
#include "psfcam/drivers/gpiod/gpiod_trigger.hpp"

#include <algorithm>
#include <cmath>
#include <mutex>
#include <system_error>
#include <thread>

namespace psfcam::drivers::gpiod {
namespace {

struct LineConfig {
  TriggerLine line;
  unsigned offset = 0;
};

class GpiodTrigger final : public TriggerIo {
 public:
  GpiodTrigger(const std::string& name, const nlohmann::json& cfg, std::unique_ptr<GpioChip> chip)
      : TriggerIo(name), chip_(std::move(chip)) {
    if (!cfg.contains("chip") || !cfg["chip"].is_string())
      bad("chip", "a GPIO chip name, number or path (gpiochip0)");
    chip_name_ = cfg["chip"];
    consumer_ = cfg.value("consumer", std::string("psfcamd"));
    const std::string clock = cfg.value("edge_clock", std::string("monotonic"));
    if (clock != "monotonic" && clock != "realtime") bad("edge_clock", "\"monotonic\" or \"realtime\"");
    edge_realtime_ = clock == "realtime";
    if (!cfg.contains("lines") || !cfg["lines"].is_array() || cfg["lines"].empty())
      bad("lines", "a list of {\"name\", \"offset\", \"output\", \"active_low\"}");
    for (std::size_t i = 0; i < cfg["lines"].size(); ++i) {
      const auto& l = cfg["lines"][i];
      const std::string field = "lines[" + std::to_string(i) + "]";
      if (!l.is_object() || !l.contains("name") || !l["name"].is_string()) bad(field + ".name", "a string");
      if (!l.contains("offset") || !l["offset"].is_number_integer() || l["offset"].get<long long>() < 0)
        bad(field + ".offset", "a line offset ≥ 0");
      LineConfig c;
      c.line.name = l["name"];
      c.line.output = l.value("output", true);
      c.line.active_low = l.value("active_low", false);
      c.offset = l["offset"].get<unsigned>();
      for (const auto& other : lines_)
        if (other.line.name == c.line.name || other.offset == c.offset)
          bad(field,
              "a unique name and offset (" + c.line.name + " / " + std::to_string(c.offset) + " repeats)");
      lines_.push_back(c);
    }
  }
  ~GpiodTrigger() override { disconnect(); }

  std::string backend() const override { return "gpiod"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    nlohmann::json lines = nlohmann::json::array();
    for (const auto& l : lines_)
      lines.push_back({{"name", l.line.name},
                       {"offset", l.offset},
                       {"output", l.line.output},
                       {"active_low", l.line.active_low}});
    return {{"backend", "gpiod"},
            {"model", "GPIO lines on " + (connected_ ? chip_->label() : chip_name_)},
            {"kind", kind()},
            {"capabilities", {"pulse", "level", "edge_timestamps", "latency_measurement"}},
            {"limits", {{"lines", lines}, {"edge_clock", edge_realtime_ ? "realtime" : "monotonic"}}},
            {"counters",
             {{"pulses", pulses_},
              {"edges", edges_},
              {"last_pulse_width_us", last_width_us_},
              {"max_pulse_width_error_us", max_width_error_us_}}},
            {"connected", connected_},
            {"last_error", last_error_}};
  }
  nlohmann::json get() const override { return nlohmann::json::object(); }
  void set(const nlohmann::json& s) override {
    if (!s.is_object() || !s.empty())
      throw DeviceError(ErrorKind::invalid_setting, name(), "settings: this device has none", "settings");
  }

  void connect() override {
    std::lock_guard lk(m_);
    try {
      chip_->close();
      chip_->open(chip_name_);
      for (const auto& l : lines_) {
        if (l.line.output) {
          chip_->request_output(l.offset, consumer_, l.line.active_low);
        } else {
          chip_->request_edges(l.offset, consumer_, l.line.active_low);
        }
      }
    } catch (const std::system_error& e) {
      chip_->close();
      connected_ = false;
      last_error_ = e.what();
      const bool busy = e.code().value() == EBUSY;
      throw DeviceError(busy ? ErrorKind::busy : ErrorKind::lost, name(),
                        name() + ": " + e.what() + (busy ? " (line held by another consumer)" : ""));
    }
    connected_ = true;
    last_error_.clear();
  }
  void disconnect() override {
    std::lock_guard lk(m_);
    if (connected_) {
      // Leave outputs inactive.
      for (const auto& l : lines_)
        if (l.line.output) try {
            chip_->set_value(l.offset, false);
          } catch (const std::system_error&) {
          }
    }
    chip_->close();
    connected_ = false;
  }
  bool connected() const override {
    std::lock_guard lk(m_);
    return connected_;
  }

  std::vector<TriggerLine> lines() const override {
    std::vector<TriggerLine> out;
    for (const auto& l : lines_) out.push_back(l.line);
    return out;
  }

  std::int64_t pulse(const std::string& line, std::chrono::microseconds width) override {
    const LineConfig& l = find(line, true);
    if (width.count() <= 0 || width.count() > 10'000'000)
      throw DeviceError(ErrorKind::invalid_setting, name(), "width: expected (0, 10 s]", "width");
    std::lock_guard lk(m_);
    require_connected();
    std::int64_t leading = 0, trailing = 0;
    guard([&] {
      const std::int64_t t0 = monotonic_ns();
      chip_->set_value(l.offset, true);
      const std::int64_t t1 = monotonic_ns();
      leading = t0 + (t1 - t0) / 2;
      const std::int64_t end = leading + width.count() * 1000;
      // Sleep most of the width, spin the rest: sleeping alone overshoots by the timer slack.
      if (end - monotonic_ns() > 200'000)
        std::this_thread::sleep_for(std::chrono::nanoseconds(end - monotonic_ns() - 100'000));
      while (monotonic_ns() < end) {
      }
      const std::int64_t t2 = monotonic_ns();
      chip_->set_value(l.offset, false);
      trailing = t2 + (monotonic_ns() - t2) / 2;
    });
    ++pulses_;
    last_width_us_ = static_cast<double>(trailing - leading) * 1e-3;
    max_width_error_us_ =
        std::max(max_width_error_us_, std::abs(last_width_us_ - static_cast<double>(width.count())));
    return leading;
  }

  void set_level(const std::string& line, bool active) override {
    const LineConfig& l = find(line, true);
    std::lock_guard lk(m_);
    require_connected();
    guard([&] { chip_->set_value(l.offset, active); });
  }

  std::optional<Edge> wait_edge(const std::string& line, std::chrono::milliseconds timeout) override {
    const LineConfig& l = find(line, false);
    std::optional<GpioEdge> e;
    {
      std::lock_guard lk(m_);
      require_connected();
    }
    // Not under the device lock: pulses on other lines go on while we wait for this edge.
    guard([&] { e = chip_->wait_edge(l.offset, timeout); });
    if (!e) return std::nullopt;
    std::lock_guard lk(m_);
    ++edges_;
    std::int64_t ts = e->timestamp_ns;
    if (edge_realtime_) ts = monotonic_ns() - (realtime_ns() - ts);
    return Edge{l.line.name, e->rising, ts};
  }

 private:
  [[noreturn]] void bad(const std::string& field, const std::string& expected) const {
    throw DeviceError(ErrorKind::invalid_setting, name(),
                      "devices." + name() + "." + field + ": expected " + expected, field);
  }
  const LineConfig& find(const std::string& line, bool output) const {
    for (const auto& l : lines_) {
      if (l.line.name != line) continue;
      if (l.line.output != output)
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          "line '" + line + "' is an " + (l.line.output ? "output" : "input") + " line",
                          "line");
      return l;
    }
    throw DeviceError(ErrorKind::invalid_setting, name(), "no trigger line named '" + line + "'", "line");
  }
  void require_connected() const {
    if (!connected_) throw DeviceError(ErrorKind::not_connected, name(), name() + " is not connected");
  }
  // A vanished chip (USB GPIO expander unplugged) is `lost`; other errno values are `io`.
  template <class F>
  void guard(F&& f) {
    try {
      f();
    } catch (const std::system_error& e) {
      const int err = e.code().value();
      const bool gone = err == ENODEV || err == ENXIO || err == EIO;
      if (gone) connected_ = false;
      last_error_ = e.what();
      throw DeviceError(gone ? ErrorKind::lost : ErrorKind::io, name(), name() + ": " + e.what());
    }
  }

  std::unique_ptr<GpioChip> chip_;
  std::string chip_name_, consumer_, last_error_;
  bool edge_realtime_ = false;
  std::vector<LineConfig> lines_;
  mutable std::mutex m_;
  bool connected_ = false;
  std::uint64_t pulses_ = 0, edges_ = 0;
  double last_width_us_ = 0, max_width_error_us_ = 0;
};

}  // namespace

std::unique_ptr<TriggerIo> make_gpiod_trigger(const std::string& name, const nlohmann::json& cfg,
                                              std::unique_ptr<GpioChip> chip) {
  auto t = std::make_unique<GpiodTrigger>(name, cfg, std::move(chip));
  try {
    t->connect();
  } catch (const DeviceError&) {
  }
  return t;
}

std::unique_ptr<TriggerIo> make_gpiod_trigger(const std::string& name, const nlohmann::json& cfg) {
  return make_gpiod_trigger(name, cfg, make_libgpiod_chip());
}

}  // namespace psfcam::drivers::gpiod
