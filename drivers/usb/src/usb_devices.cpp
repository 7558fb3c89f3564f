// The three psfcam devices a USB rig controller provides, each a thin client of the shared
// RigController: voice-coil focus, LCoS pattern index, trigger lines.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <map>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "psfcam/drivers/usb/rig_controller.hpp"

namespace psfcam::drivers::usb {
namespace {

double number_or(const std::string& device, const nlohmann::json& cfg, const char* key, double fallback) {
  if (!cfg.contains(key)) return fallback;
  if (!cfg[key].is_number())
    throw DeviceError(ErrorKind::invalid_setting, device,
                      "devices." + device + "." + key + ": expected a number", key);
  return cfg[key].get<double>();
}

nlohmann::json link_json(const RigController& rig) {
  const RigCounters c = rig.counters();
  return {{"requests", c.requests},     {"timeouts", c.timeouts}, {"stale_replies", c.stale_replies},
          {"crc_errors", c.crc_errors}, {"events", c.events},     {"reconnects", c.reconnects},
          {"unplugs", c.unplugs}};
}

std::string board_model(const RigController& rig) {
  const auto& h = rig.hello();
  return "psfcam USB rig controller (firmware " + std::to_string(h.fw_major) + "." +
         std::to_string(h.fw_minor) + ", protocol " + std::to_string(h.protocol) + ")";
}

// ---- voice coil ----

class UsbFocusActuator final : public FocusActuator {
 public:
  UsbFocusActuator(const std::string& name, const nlohmann::json& cfg, std::shared_ptr<RigController> rig)
      : FocusActuator(name), cfg_(cfg), rig_(std::move(rig)) {
    poll_ms_ = static_cast<int>(number_or(name, cfg, "poll_ms", 2));
  }
  ~UsbFocusActuator() override {
    if (rig_->state() == RigController::State::ready) try {
        stop();
      } catch (const DeviceError&) {
      }
  }
  std::string backend() const override { return "usb"; }
  nlohmann::json describe() const override {
    const ActuatorLimits l = limits();
    return {{"backend", "usb"},
            {"model", board_model(*rig_) + " voice coil"},
            {"kind", kind()},
            {"endpoint", rig_->endpoint()},
            {"capabilities", {"move_to", "readback", "stop", "park", "board_timestamps"}},
            {"limits",
             {{"min_mm", l.min_mm},
              {"max_mm", l.max_mm},
              {"max_speed_mm_s", l.max_speed_mm_s},
              {"max_accel_mm_s2", l.max_accel_mm_s2},
              {"latency_ms", l.latency_ms},
              {"position_noise_mm", l.position_noise_mm},
              {"park_mm", l.park_mm}}},
            {"counters",
             {{"moves", moves_.load()}, {"readbacks", readbacks_.load()}, {"link", link_json(*rig_)}}},
            {"link_state", RigController::to_string(rig_->state())},
            {"connected", connected()}};
  }
  nlohmann::json get() const override {
    return {{"target_mm", target_mm_.load()}, {"speed_mm_s", speed_mm_s_.load()}};
  }
  void set(const nlohmann::json& s) override {
    if (!s.is_object())
      throw DeviceError(ErrorKind::invalid_setting, name(), "settings: expected an object", "settings");
    for (const auto& [k, v] : s.items())
      if ((k != "target_mm" && k != "speed_mm_s") || !v.is_number())
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          k + ": unknown or not a number (known: target_mm, speed_mm_s)", k);
    if (s.contains("target_mm")) move_to(s["target_mm"], s.value("speed_mm_s", limits().max_speed_mm_s));
  }
  void connect() override { rig_->connect(name()); }
  void disconnect() override {
    try {
      stop();
    } catch (const DeviceError&) {
    }
  }
  bool connected() const override { return rig_->state() == RigController::State::ready; }

  ActuatorLimits limits() const override {
    const auto& h = rig_->hello();
    ActuatorLimits l;
    // The board reports its travel and speed; the profile may narrow them, never widen.
    const double board_min = h.coil_min_um * 1e-3, board_max = h.coil_max_um * 1e-3;
    const bool known = h.coil_max_um > h.coil_min_um;
    l.min_mm = std::max(known ? board_min : 0.0, number_or(name(), cfg_, "min_mm", known ? board_min : 0.0));
    l.max_mm = std::min(known ? board_max : 1.0, number_or(name(), cfg_, "max_mm", known ? board_max : 1.0));
    const double board_speed = h.coil_max_speed_um_s > 0 ? h.coil_max_speed_um_s * 1e-3 : 10.0;
    l.max_speed_mm_s = std::min(board_speed, number_or(name(), cfg_, "max_speed_mm_s", board_speed));
    l.max_accel_mm_s2 = number_or(name(), cfg_, "max_accel_mm_s2", 2000.0);
    l.latency_ms = number_or(name(), cfg_, "latency_ms", 1.0);
    l.position_noise_mm = 1e-3;  // 1 µm: the protocol's position unit
    l.park_mm = std::clamp(number_or(name(), cfg_, "park_mm", l.min_mm), l.min_mm, l.max_mm);
    return l;
  }

  void move_to(double target_mm, double speed_mm_s) override {
    const ActuatorLimits l = limits();
    if (!(target_mm >= l.min_mm - 1e-9 && target_mm <= l.max_mm + 1e-9))
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "target " + std::to_string(target_mm) + " mm is outside the travel [" +
                            std::to_string(l.min_mm) + ", " + std::to_string(l.max_mm) + "] mm",
                        "target_mm");
    if (!(speed_mm_s > 0 && speed_mm_s <= l.max_speed_mm_s * (1 + 1e-9)))
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "speed " + std::to_string(speed_mm_s) + " mm/s is outside (0, " +
                            std::to_string(l.max_speed_mm_s) + "] mm/s",
                        "speed_mm_s");
    rig_->transact(name(), Command::coil_move,
                   PayloadWriter()
                       .i32(static_cast<std::int32_t>(std::lround(target_mm * 1000)))
                       .u32(static_cast<std::uint32_t>(std::lround(speed_mm_s * 1000)))
                       .take());
    target_mm_ = target_mm;
    speed_mm_s_ = speed_mm_s;
    ++moves_;
  }
  void wait_idle(std::chrono::milliseconds timeout) override {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (status().moving) {
      if (std::chrono::steady_clock::now() >= deadline)
        throw DeviceError(ErrorKind::timeout, name(),
                          name() + ": move did not finish within " + std::to_string(timeout.count()) + " ms");
      std::this_thread::sleep_for(std::chrono::milliseconds(poll_ms_));
    }
  }
  PositionSample position() override {
    const CoilStatus s = status();
    ++readbacks_;
    return {s.position_um * 1e-3, rig_->board_to_host_ns(s.board_time_us), s.moving};
  }
  bool moving() override { return status().moving; }
  void stop() override { rig_->transact(name(), Command::coil_stop, {}); }
  void park() override {
    const ActuatorLimits l = limits();
    move_to(l.park_mm, l.max_speed_mm_s);
    wait_idle(
        std::chrono::milliseconds(static_cast<int>(1000 + 2000 * (l.max_mm - l.min_mm) / l.max_speed_mm_s)));
  }

 private:
  CoilStatus status() {
    const auto reply = rig_->transact(name(), Command::coil_status, {});
    PayloadReader r(reply);
    try {
      const CoilStatus s = parse_coil_status(r);
      if (s.fault)
        throw DeviceError(ErrorKind::io, name(), name() + ": the voice-coil driver reports a fault");
      return s;
    } catch (const std::out_of_range& e) {
      throw DeviceError(ErrorKind::io, name(), name() + ": malformed coil status: " + e.what());
    }
  }

  const nlohmann::json cfg_;
  std::shared_ptr<RigController> rig_;
  int poll_ms_ = 2;
  std::atomic<double> target_mm_{0}, speed_mm_s_{0};
  std::atomic<std::uint64_t> moves_{0}, readbacks_{0};
};

// ---- LCoS pattern index ----

class UsbApertureModulator final : public ApertureModulator {
 public:
  UsbApertureModulator(const std::string& name, const nlohmann::json& cfg, std::shared_ptr<RigController> rig)
      : ApertureModulator(name), cfg_(cfg), rig_(std::move(rig)) {}
  std::string backend() const override { return "usb"; }
  nlohmann::json describe() const override {
    const ModulatorLimits l = limits();
    std::lock_guard lk(m_);
    return {{"backend", "usb"},
            {"model", board_model(*rig_) + " LCoS"},
            {"kind", kind()},
            {"endpoint", rig_->endpoint()},
            {"capabilities", {"upload", "select", "pattern_readback"}},
            {"limits",
             {{"width", l.width},
              {"height", l.height},
              {"slots", l.slots},
              {"fill_factor", l.fill_factor},
              {"contrast", l.contrast},
              {"max_rate_hz", l.max_rate_hz},
              {"switch_latency_ms", l.switch_latency_ms}}},
            {"counters", {{"uploads", uploads_}, {"selects", selects_}, {"link", link_json(*rig_)}}},
            {"selected", selected_},
            {"connected", rig_->state() == RigController::State::ready}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return {{"selected", selected_}};
  }
  void set(const nlohmann::json& s) override {
    if (!s.is_object() || (s.size() == 1 && !s.contains("selected")) || s.size() > 1 ||
        (s.contains("selected") && !s["selected"].is_number_integer()))
      throw DeviceError(ErrorKind::invalid_setting, name(), "settings: only {\"selected\": slot} is settable",
                        "selected");
    if (s.contains("selected")) select(s["selected"]);
  }
  void connect() override { rig_->connect(name()); }
  void disconnect() override {}
  bool connected() const override { return rig_->state() == RigController::State::ready; }

  ModulatorLimits limits() const override {
    const auto& h = rig_->hello();
    ModulatorLimits l;
    if (h.lcos_width) l.width = h.lcos_width;
    if (h.lcos_height) l.height = h.lcos_height;
    if (h.pattern_slots) l.slots = h.pattern_slots;
    l.fill_factor = number_or(name(), cfg_, "fill_factor", l.fill_factor);
    l.contrast = number_or(name(), cfg_, "contrast", l.contrast);
    l.max_rate_hz = number_or(name(), cfg_, "max_rate_hz", l.max_rate_hz);
    l.switch_latency_ms = number_or(name(), cfg_, "switch_latency_ms", l.switch_latency_ms);
    return l;
  }

  // The pattern is resampled to the panel, sent as 8-bit grey in chunks, then committed with its
  // CRC so a slot never holds half a pattern.
  void upload(int slot, const cv::Mat& pattern) override {
    const ModulatorLimits l = limits();
    check_slot(slot, l);
    if (pattern.empty() || pattern.type() != CV_32FC1)
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "pattern: expected a CV_32FC1 transmittance image", "pattern");
    cv::Mat resized, grey;
    const bool enlarging = l.width >= pattern.cols && l.height >= pattern.rows;
    cv::resize(pattern, resized, cv::Size(l.width, l.height), 0, 0,
               enlarging ? cv::INTER_NEAREST : cv::INTER_AREA);
    resized.convertTo(grey, CV_8UC1, 255.0);
    const std::size_t total = grey.total();
    constexpr std::size_t chunk = 512;
    for (std::size_t off = 0; off < total; off += chunk) {
      const std::size_t n = std::min(chunk, total - off);
      rig_->transact(name(), Command::pattern_write,
                     PayloadWriter()
                         .u16(static_cast<std::uint16_t>(slot))
                         .u32(static_cast<std::uint32_t>(off))
                         .bytes(grey.data + off, n)
                         .take());
    }
    rig_->transact(name(), Command::pattern_commit,
                   PayloadWriter()
                       .u16(static_cast<std::uint16_t>(slot))
                       .u16(static_cast<std::uint16_t>(l.width))
                       .u16(static_cast<std::uint16_t>(l.height))
                       .u16(crc16(grey.data, total))
                       .take());
    std::lock_guard lk(m_);
    patterns_[slot] = pattern.clone();
    ++uploads_;
  }
  std::int64_t select(int slot) override {
    check_slot(slot, limits());
    const auto reply = rig_->transact(name(), Command::pattern_select,
                                      PayloadWriter().u16(static_cast<std::uint16_t>(slot)).take());
    PayloadReader r(reply);
    std::uint32_t settle_us = 0;
    try {
      settle_us = r.u32();
    } catch (const std::out_of_range& e) {
      throw DeviceError(ErrorKind::io, name(), name() + ": malformed select reply: " + e.what());
    }
    const std::int64_t stable = monotonic_ns() + static_cast<std::int64_t>(settle_us) * 1000;
    {
      std::lock_guard lk(m_);
      selected_ = slot;
      ++selects_;
    }
    const std::int64_t rest = stable - monotonic_ns();
    if (rest > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(rest));
    return stable;
  }
  int selected() const override {
    std::lock_guard lk(m_);
    return selected_;
  }
  cv::Mat pattern(int slot) const override {
    std::lock_guard lk(m_);
    const auto it = patterns_.find(slot);
    return it == patterns_.end() ? cv::Mat() : it->second.clone();
  }

 private:
  void check_slot(int slot, const ModulatorLimits& l) const {
    if (slot < 0 || slot >= l.slots)
      throw DeviceError(
          ErrorKind::invalid_setting, name(),
          "slot " + std::to_string(slot) + " is outside [0, " + std::to_string(l.slots - 1) + "]", "slot");
  }
  const nlohmann::json cfg_;
  std::shared_ptr<RigController> rig_;
  mutable std::mutex m_;
  std::map<int, cv::Mat> patterns_;
  int selected_ = -1;
  std::uint64_t uploads_ = 0, selects_ = 0;
};

// ---- trigger lines ----

class UsbTriggerIo final : public TriggerIo {
 public:
  UsbTriggerIo(const std::string& name, const nlohmann::json& cfg, std::shared_ptr<RigController> rig)
      : TriggerIo(name), rig_(std::move(rig)) {
    const auto lines = cfg.value("lines", nlohmann::json::array());
    if (!lines.is_array() || lines.empty())
      throw DeviceError(ErrorKind::invalid_setting, name,
                        "devices." + name + ".lines: expected a list of lines", "lines");
    for (const auto& l : lines) {
      if (!l.is_object() || !l.contains("name") || !l["name"].is_string() || !l.contains("index") ||
          !l["index"].is_number_integer() || l["index"].get<int>() < 0 || l["index"].get<int>() > 255)
        throw DeviceError(ErrorKind::invalid_setting, name,
                          "devices." + name + ".lines: expected {\"name\", \"index\" 0..255, \"output\"}",
                          "lines");
      lines_.push_back({l["name"], l.value("output", true), l.value("active_low", false)});
      index_.push_back(static_cast<std::uint8_t>(l["index"].get<int>()));
    }
  }
  std::string backend() const override { return "usb"; }
  nlohmann::json describe() const override {
    nlohmann::json lines = nlohmann::json::array();
    for (std::size_t i = 0; i < lines_.size(); ++i)
      lines.push_back({{"name", lines_[i].name},
                       {"index", index_[i]},
                       {"output", lines_[i].output},
                       {"active_low", lines_[i].active_low}});
    return {{"backend", "usb"},
            {"model", board_model(*rig_) + " trigger lines"},
            {"kind", kind()},
            {"endpoint", rig_->endpoint()},
            {"capabilities", {"pulse", "level", "edge_timestamps", "board_timestamps"}},
            {"limits", {{"lines", lines}}},
            {"counters", {{"pulses", pulses_.load()}, {"edges", edges_.load()}, {"link", link_json(*rig_)}}},
            {"connected", connected()}};
  }
  nlohmann::json get() const override { return nlohmann::json::object(); }
  void set(const nlohmann::json& s) override {
    if (!s.is_object() || !s.empty())
      throw DeviceError(ErrorKind::invalid_setting, name(), "settings: this device has none", "settings");
  }
  void connect() override { rig_->connect(name()); }
  void disconnect() override {}
  bool connected() const override { return rig_->state() == RigController::State::ready; }
  std::vector<TriggerLine> lines() const override { return lines_; }

  // The board times the pulse and reports the leading edge on its clock.
  std::int64_t pulse(const std::string& line, std::chrono::microseconds width) override {
    const std::uint8_t idx = find(line, true);
    if (width.count() <= 0 || width.count() > 0xFFFFFFFF)
      throw DeviceError(ErrorKind::invalid_setting, name(), "width: expected > 0 µs", "width");
    const auto reply =
        rig_->transact(name(), Command::trigger_pulse,
                       PayloadWriter().u8(idx).u32(static_cast<std::uint32_t>(width.count())).u32(0).take());
    PayloadReader r(reply);
    try {
      const std::uint64_t board_us = r.u64();
      ++pulses_;
      return rig_->board_to_host_ns(board_us);
    } catch (const std::out_of_range& e) {
      throw DeviceError(ErrorKind::io, name(), name() + ": malformed pulse reply: " + e.what());
    }
  }
  void set_level(const std::string& line, bool active) override {
    const std::uint8_t idx = find(line, true);
    rig_->transact(name(), Command::trigger_level, PayloadWriter().u8(idx).u8(active ? 1 : 0).take());
  }
  std::optional<Edge> wait_edge(const std::string& line, std::chrono::milliseconds timeout) override {
    const std::uint8_t idx = find(line, false);
    const auto e = rig_->wait_edge(name(), idx, timeout);
    if (!e) return std::nullopt;
    ++edges_;
    return Edge{line, e->rising, rig_->board_to_host_ns(e->board_time_us)};
  }

 private:
  std::uint8_t find(const std::string& line, bool output) const {
    for (std::size_t i = 0; i < lines_.size(); ++i) {
      if (lines_[i].name != line) continue;
      if (lines_[i].output != output)
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          "line '" + line + "' is an " + (output ? "input" : "output") + " line", "line");
      return index_[i];
    }
    throw DeviceError(ErrorKind::invalid_setting, name(), "no trigger line named '" + line + "'", "line");
  }
  std::shared_ptr<RigController> rig_;
  std::vector<TriggerLine> lines_;
  std::vector<std::uint8_t> index_;
  std::atomic<std::uint64_t> pulses_{0}, edges_{0};
};

template <class D, class Base>
std::unique_ptr<Base> make_connected(const std::string& name, const nlohmann::json& cfg,
                                     std::shared_ptr<RigController> rig) {
  auto d = std::make_unique<D>(name, cfg, std::move(rig));
  try {
    d->connect();  // an absent board is reported by describe() and connected later (hot-plug)
  } catch (const DeviceError&) {
  }
  return d;
}

}  // namespace

std::unique_ptr<FocusActuator> make_usb_focus_actuator(const std::string& name, const nlohmann::json& cfg,
                                                       std::shared_ptr<RigController> rig) {
  return make_connected<UsbFocusActuator, FocusActuator>(name, cfg, std::move(rig));
}
std::unique_ptr<ApertureModulator> make_usb_aperture_modulator(const std::string& name,
                                                               const nlohmann::json& cfg,
                                                               std::shared_ptr<RigController> rig) {
  return make_connected<UsbApertureModulator, ApertureModulator>(name, cfg, std::move(rig));
}
std::unique_ptr<TriggerIo> make_usb_trigger_io(const std::string& name, const nlohmann::json& cfg,
                                               std::shared_ptr<RigController> rig) {
  return make_connected<UsbTriggerIo, TriggerIo>(name, cfg, std::move(rig));
}

}  // namespace psfcam::drivers::usb
