#include "sim_usb_board.hpp"

#if defined(PSFCAM_HAVE_USB)
#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <map>
#include <mutex>
#include <utility>
#include <vector>

#include "psfcam/drivers/device.hpp"
#include "psfcam/drivers/mock/trapezoidal_move.hpp"

namespace psfcam::drivers {
namespace {

using usb::Command;
using usb::PayloadReader;
using usb::PayloadWriter;
using usb::Status;

constexpr int kNotWired = -1;
constexpr std::size_t kMaxQueuedEvents = 4096;  // the board's event FIFO; the oldest are dropped

// The voice coil moves in µm, µm/s and µm/s².
using CoilMove = mock::TrapezoidalMove;

struct WiringCfg {
  int camera_trigger = kNotWired, camera_strobe = kNotWired;
  std::int64_t trigger_latency_ns = 2'000, strobe_latency_ns = 3'000, loopback_latency_ns = 35'000;
  std::multimap<int, int> loopback;  // output line → input line
};

struct BoardCfg {
  double min_um = 0, max_um = 500, max_speed_um_s = 20'000, max_accel_um_s2 = 2e6;
  std::int64_t latency_ns = 1'000'000, usb_latency_ns = 50'000, uptime_ns = 5'000'000'000;
  int slots = 16, width = 128, height = 128, lines = 8;
  std::uint32_t switch_us = 5000;
};

double number(const nlohmann::json& o, const char* key, double fallback, const char* section) {
  if (!o.contains(key)) return fallback;
  if (!o[key].is_number())
    throw DeviceError(ErrorKind::invalid_setting, "usb",
                      std::string(section) + "." + key + ": expected a number", key);
  return o[key].get<double>();
}

WiringCfg parse_wiring(const nlohmann::json& w) {
  WiringCfg c;
  c.camera_trigger = static_cast<int>(number(w, "camera_trigger", kNotWired, "sim_wiring"));
  c.camera_strobe = static_cast<int>(number(w, "camera_strobe", kNotWired, "sim_wiring"));
  c.trigger_latency_ns = static_cast<std::int64_t>(number(w, "trigger_latency_us", 2, "sim_wiring") * 1e3);
  c.strobe_latency_ns = static_cast<std::int64_t>(number(w, "strobe_latency_us", 3, "sim_wiring") * 1e3);
  c.loopback_latency_ns = static_cast<std::int64_t>(number(w, "loopback_latency_us", 35, "sim_wiring") * 1e3);
  for (const auto& pair : w.value("loopback", nlohmann::json::array())) {
    if (!pair.is_array() || pair.size() != 2 || !pair[0].is_number_integer() || !pair[1].is_number_integer())
      throw DeviceError(ErrorKind::invalid_setting, "usb",
                        "sim_wiring.loopback: expected [output line, input line] pairs", "loopback");
    c.loopback.emplace(pair[0].get<int>(), pair[1].get<int>());
  }
  return c;
}

BoardCfg parse_board(const nlohmann::json& b) {
  BoardCfg c;
  c.min_um = number(b, "min_mm", 0.0, "sim_board") * 1e3;
  c.max_um = number(b, "max_mm", 0.5, "sim_board") * 1e3;
  c.max_speed_um_s = number(b, "max_speed_mm_s", 20.0, "sim_board") * 1e3;
  c.max_accel_um_s2 = number(b, "max_accel_mm_s2", 2000.0, "sim_board") * 1e3;
  c.latency_ns = static_cast<std::int64_t>(number(b, "latency_ms", 1.0, "sim_board") * 1e6);
  c.usb_latency_ns = static_cast<std::int64_t>(number(b, "usb_latency_us", 50.0, "sim_board") * 1e3);
  c.uptime_ns = static_cast<std::int64_t>(number(b, "uptime_s", 5.0, "sim_board") * 1e9);
  c.slots = static_cast<int>(number(b, "pattern_slots", 16, "sim_board"));
  c.width = static_cast<int>(number(b, "lcos_width", 128, "sim_board"));
  c.height = static_cast<int>(number(b, "lcos_height", 128, "sim_board"));
  c.lines = static_cast<int>(number(b, "lines", 8, "sim_board"));
  c.switch_us = static_cast<std::uint32_t>(number(b, "switch_us", 5000, "sim_board"));
  if (!(c.max_um > c.min_um) || c.max_speed_um_s <= 0 || c.max_accel_um_s2 <= 0 || c.slots < 1 ||
      c.slots > 0xFFFF || c.width < 1 || c.width > 0xFFFF || c.height < 1 || c.height > 0xFFFF ||
      c.lines < 1 || c.lines > 255 || c.usb_latency_ns < 0 || c.latency_ns < 0 || c.uptime_ns < 0)
    throw DeviceError(ErrorKind::invalid_setting, "usb",
                      "sim_board: travel, speed, acceleration, slots, panel size and lines must be positive",
                      "sim_board");
  return c;
}

// A reply: its status and data.
struct Answer {
  Status status = Status::ok;
  std::vector<std::uint8_t> data;
};
Answer refuse(Status s) { return {s, {}}; }

class SimUsbBoard final : public usb::UsbTransport {
 public:
  SimUsbBoard(const nlohmann::json& cfg, std::shared_ptr<mock::World> world)
      : world_(std::move(world)),
        wiring_(parse_wiring(cfg.value("sim_wiring", nlohmann::json::object()))),
        board_(parse_board(cfg.value("sim_board", nlohmann::json::object()))),
        boot_ns_(monotonic_ns() - board_.uptime_ns),
        levels_(static_cast<std::size_t>(board_.lines), false) {
    coil_ = CoilMove{0, board_.min_um, board_.min_um, board_.max_speed_um_s, board_.max_accel_um_s2};
    // The board's input capture is wired to the camera's exposure-active output. The wire's lock
    // is never taken under the board's: the camera raises the strobe holding the wire's lock, and
    // strobe() then takes the board's.
    if (wiring_.camera_strobe != kNotWired) {
      std::lock_guard wl(world_->wiring_m);
      world_->camera_strobe_out = [this](std::int64_t t) { strobe(t); };
    }
  }
  ~SimUsbBoard() override {
    if (wiring_.camera_strobe == kNotWired) return;
    std::lock_guard wl(world_->wiring_m);
    world_->camera_strobe_out = nullptr;
  }

  void open() override {
    std::lock_guard lk(m_);
    open_ = true;
    from_host_.clear();
    to_host_.clear();
    queued_events_ = 0;
    ready_.clear();
  }
  void close() override {
    std::lock_guard lk(m_);
    open_ = false;
  }
  bool is_open() const override {
    std::lock_guard lk(m_);
    return open_;
  }
  std::string describe() const override { return "simulated USB rig controller (mock camera wiring)"; }
  void set_hotplug_handler(std::function<void(bool)>) override {}  // the simulated board stays plugged in

  // Host → board: each complete command is answered as the board would, `usb_latency_us` after it
  // was sent; its reply reaches the host as long again after that.
  void write(const std::vector<std::uint8_t>& bytes, std::chrono::milliseconds) override {
    std::vector<std::int64_t> camera_edges;
    {
      std::lock_guard lk(m_);
      require_open();
      const std::int64_t at_board = monotonic_ns() + board_.usb_latency_ns;
      from_host_.feed(bytes.data(), bytes.size());
      while (auto m = from_host_.next()) {
        const Answer a = answer(*m, at_board, camera_edges);
        std::vector<std::uint8_t> payload{static_cast<std::uint8_t>(a.status)};
        payload.insert(payload.end(), a.data.begin(), a.data.end());
        queue(at_board + board_.usb_latency_ns,
              usb::encode_frame({static_cast<std::uint8_t>(m->type | usb::kReplyBit), m->seq, payload}),
              false);
      }
      cv_.notify_all();
    }
    // The camera's side of the wire takes its own locks (and may raise the strobe).
    for (const std::int64_t t : camera_edges) world_->trigger_camera(t);
  }

  // Board → host: the bytes of the frames that have reached the host by now.
  std::size_t read(std::uint8_t* out, std::size_t capacity, std::chrono::milliseconds timeout) override {
    std::unique_lock lk(m_);
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      require_open();
      const std::int64_t now = monotonic_ns();
      while (!to_host_.empty() && to_host_.begin()->first <= now) {
        const Outgoing& o = to_host_.begin()->second;
        ready_.insert(ready_.end(), o.bytes.begin(), o.bytes.end());
        if (o.event) --queued_events_;
        to_host_.erase(to_host_.begin());
      }
      if (!ready_.empty()) {
        const std::size_t n = std::min(capacity, ready_.size());
        std::copy_n(ready_.begin(), n, out);
        ready_.erase(ready_.begin(), ready_.begin() + static_cast<std::ptrdiff_t>(n));
        return n;
      }
      if (std::chrono::steady_clock::now() >= deadline) return 0;
      auto wake = std::min(deadline, std::chrono::steady_clock::now() + std::chrono::milliseconds(1));
      if (!to_host_.empty())
        wake = std::min(wake,
                        std::chrono::steady_clock::now() + std::chrono::nanoseconds(std::max<std::int64_t>(
                                                               0, to_host_.begin()->first - monotonic_ns())));
      cv_.wait_until(lk, wake);
    }
  }

 private:
  struct Outgoing {
    std::vector<std::uint8_t> bytes;
    bool event = false;
  };

  void require_open() const {
    if (!open_) throw usb::TransportError(ErrorKind::lost, "simulated board: link not open");
  }
  std::uint64_t board_us(std::int64_t host_ns) const {
    return static_cast<std::uint64_t>(std::max<std::int64_t>(0, host_ns - boot_ns_) / 1000);
  }
  // Called with m_ held: a frame that reaches the host at `due_ns`.
  void queue(std::int64_t due_ns, std::vector<std::uint8_t> bytes, bool event) {
    to_host_.emplace(due_ns, Outgoing{std::move(bytes), event});
    if (!event || ++queued_events_ <= kMaxQueuedEvents) return;
    for (auto it = to_host_.begin(); it != to_host_.end(); ++it)
      if (it->second.event) {
        to_host_.erase(it);
        --queued_events_;
        break;
      }
  }
  // Called with m_ held: an input edge latched at host instant t, sent as it happens.
  void edge_event(int line, bool rising, std::int64_t t) {
    if (!open_) return;  // nobody listens: the board drops its events
    PayloadWriter w;
    usb::write_edge(w, {static_cast<std::uint8_t>(line), rising, board_us(t)});
    queue(t + board_.usb_latency_ns,
          usb::encode_frame({static_cast<std::uint8_t>(usb::Event::edge), ++event_seq_, w.take()}), true);
  }
  void strobe(std::int64_t t) {
    std::lock_guard lk(m_);
    edge_event(wiring_.camera_strobe, true, t + wiring_.strobe_latency_ns);
    cv_.notify_all();
  }
  // Called with m_ held: output `line` rose at host instant t (and falls `width_ns` later).
  void output_rose(int line, std::int64_t t, std::int64_t width_ns, std::vector<std::int64_t>& camera_edges) {
    if (line == wiring_.camera_trigger) camera_edges.push_back(t + wiring_.trigger_latency_ns);
    const auto [first, last] = wiring_.loopback.equal_range(line);
    for (auto it = first; it != last; ++it) {
      edge_event(it->second, true, t + wiring_.loopback_latency_ns);
      if (width_ns > 0) edge_event(it->second, false, t + wiring_.loopback_latency_ns + width_ns);
    }
  }

  Answer answer(const usb::Message& m, std::int64_t t, std::vector<std::int64_t>& camera_edges) {
    PayloadReader r(m.payload);
    try {
      switch (static_cast<Command>(m.type)) {
        case Command::hello:
          return hello(t);
        case Command::time:
          return {Status::ok, PayloadWriter().u64(board_us(t)).take()};
        case Command::coil_move:
          return coil_move(r, t);
        case Command::coil_stop: {
          const double p = coil_.at(t);
          coil_ = CoilMove{t, p, p, board_.max_speed_um_s, board_.max_accel_um_s2};
          return {};
        }
        case Command::coil_status:
          return coil_status(t);
        case Command::pattern_write:
          return pattern_write(r, m.payload);
        case Command::pattern_commit:
          return pattern_commit(r);
        case Command::pattern_select:
          return pattern_select(r);
        case Command::trigger_pulse:
          return trigger_pulse(r, t, camera_edges);
        case Command::trigger_level:
          return trigger_level(r, t, camera_edges);
      }
      return refuse(Status::unknown_command);
    } catch (const std::out_of_range&) {
      return refuse(Status::bad_request);  // a short payload
    }
  }

  Answer hello(std::int64_t t) const {
    usb::HelloReply h;
    h.protocol = usb::kProtocolVersion;
    h.fw_major = 1;
    h.fw_minor = 0;
    h.pattern_slots = static_cast<std::uint16_t>(board_.slots);
    h.lcos_width = static_cast<std::uint16_t>(board_.width);
    h.lcos_height = static_cast<std::uint16_t>(board_.height);
    h.coil_min_um = static_cast<std::int32_t>(std::lround(board_.min_um));
    h.coil_max_um = static_cast<std::int32_t>(std::lround(board_.max_um));
    h.coil_max_speed_um_s = static_cast<std::uint32_t>(std::lround(board_.max_speed_um_s));
    h.trigger_lines = static_cast<std::uint8_t>(board_.lines);
    h.board_time_us = board_us(t);
    PayloadWriter w;
    usb::write_hello(w, h);
    return {Status::ok, w.take()};
  }

  // The move starts after the coil driver's latency, at the commanded speed up to the board's
  // maximum, from where the coil is then.
  Answer coil_move(PayloadReader& r, std::int64_t t) {
    const double target = r.i32();
    const double speed = r.u32();
    if (target < board_.min_um || target > board_.max_um || speed <= 0) return refuse(Status::out_of_range);
    const std::int64_t t0 = t + board_.latency_ns;
    coil_ =
        CoilMove{t0, coil_.at(t0), target, std::min(speed, board_.max_speed_um_s), board_.max_accel_um_s2};
    return {};
  }
  Answer coil_status(std::int64_t t) const {
    usb::CoilStatus s;
    const double p = coil_.at(t);
    s.position_um = static_cast<std::int32_t>(std::lround(p));
    s.moving = t < coil_.end_ns();
    // The coil holds against its flexure: its current follows the deflection (nominal 0.4 mA/µm).
    s.current_ma = static_cast<std::int16_t>(std::lround(0.4 * (p - board_.min_um)));
    s.board_time_us = board_us(t);
    PayloadWriter w;
    usb::write_coil_status(w, s);
    return {Status::ok, w.take()};
  }

  Answer pattern_write(PayloadReader& r, const std::vector<std::uint8_t>& payload) {
    const int slot = r.u16();
    const std::uint32_t offset = r.u32();
    const std::size_t n = r.left(), size = static_cast<std::size_t>(board_.width) * board_.height;
    if (slot >= board_.slots || offset + n > size) return refuse(Status::out_of_range);
    auto& staging = staging_[slot];
    staging.resize(size, 0);
    std::copy(payload.end() - static_cast<std::ptrdiff_t>(n), payload.end(),
              staging.begin() + static_cast<std::ptrdiff_t>(offset));
    return {};
  }
  // The staged pattern replaces the slot's only when its size and CRC match.
  Answer pattern_commit(PayloadReader& r) {
    const int slot = r.u16();
    const int width = r.u16(), height = r.u16();
    const std::uint16_t crc = r.u16();
    if (slot >= board_.slots) return refuse(Status::out_of_range);
    const auto it = staging_.find(slot);
    if (width != board_.width || height != board_.height || it == staging_.end() ||
        usb::crc16(it->second.data(), it->second.size()) != crc)
      return refuse(Status::bad_request);
    committed_[slot] = it->second;
    return {};
  }
  Answer pattern_select(PayloadReader& r) {
    const int slot = r.u16();
    if (slot >= board_.slots) return refuse(Status::out_of_range);
    selected_ = slot;
    return {Status::ok, PayloadWriter().u32(board_.switch_us).take()};
  }

  Answer trigger_pulse(PayloadReader& r, std::int64_t t, std::vector<std::int64_t>& camera_edges) {
    const int line = r.u8();
    const std::uint32_t width_us = r.u32(), delay_us = r.u32();
    if (line >= board_.lines || width_us == 0) return refuse(Status::out_of_range);
    const std::int64_t lead = t + static_cast<std::int64_t>(delay_us) * 1000;
    output_rose(line, lead, static_cast<std::int64_t>(width_us) * 1000, camera_edges);
    return {Status::ok, PayloadWriter().u64(board_us(lead)).take()};
  }
  Answer trigger_level(PayloadReader& r, std::int64_t t, std::vector<std::int64_t>& camera_edges) {
    const int line = r.u8();
    const bool active = r.u8() != 0;
    if (line >= board_.lines) return refuse(Status::out_of_range);
    const bool was = levels_[static_cast<std::size_t>(line)];
    levels_[static_cast<std::size_t>(line)] = active;
    if (active && !was) output_rose(line, t, 0, camera_edges);
    if (!active && was) {
      const auto [first, last] = wiring_.loopback.equal_range(line);
      for (auto it = first; it != last; ++it) edge_event(it->second, false, t + wiring_.loopback_latency_ns);
    }
    return {};
  }

  std::shared_ptr<mock::World> world_;
  const WiringCfg wiring_;
  const BoardCfg board_;
  const std::int64_t boot_ns_;  // host instant of the board's clock zero
  mutable std::mutex m_;
  std::condition_variable cv_;
  bool open_ = false;
  usb::FrameDecoder from_host_;
  std::multimap<std::int64_t, Outgoing> to_host_;  // by the host instant each frame arrives
  std::size_t queued_events_ = 0;
  std::deque<std::uint8_t> ready_;  // arrived, not yet read
  std::uint16_t event_seq_ = 0;
  CoilMove coil_;
  std::map<int, std::vector<std::uint8_t>> staging_, committed_;
  int selected_ = -1;
  std::vector<bool> levels_;
};

}  // namespace

std::unique_ptr<usb::UsbTransport> make_sim_usb_board(const nlohmann::json& cfg,
                                                      std::shared_ptr<mock::World> world) {
  return std::make_unique<SimUsbBoard>(cfg, std::move(world));
}

}  // namespace psfcam::drivers
#endif
