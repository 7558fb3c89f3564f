// The rig controller's link state machine: request/reply with sequence numbers, events queued,
// timeouts counted, loss detected (transport error, hot-plug removal, N timeouts in a row).
#include "psfcam/drivers/usb/rig_controller.hpp"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <map>
#include <thread>

namespace psfcam::drivers::usb {

std::string UsbIdentity::key() const {
  char buf[16];
  std::snprintf(buf, sizeof buf, "%04x:%04x", vendor_id, product_id);
  return std::string(buf) + (serial.empty() ? "" : ":" + serial);
}

UsbIdentity parse_usb_identity(const std::string& device, const nlohmann::json& cfg) {
  UsbIdentity id;
  auto hex16 = [&](const char* key, std::uint16_t& out) {
    if (!cfg.contains(key)) return;
    const auto& v = cfg[key];
    long value = -1;
    if (v.is_number_integer())
      value = v.get<long>();
    else if (v.is_string())
      value = std::strtol(v.get<std::string>().c_str(), nullptr, 0);
    if (value < 0 || value > 0xFFFF)
      throw DeviceError(ErrorKind::invalid_setting, device,
                        "devices." + device + "." + key + ": expected a 16-bit id (\"0x1209\" or 4617)", key);
    out = static_cast<std::uint16_t>(value);
  };
  hex16("vendor_id", id.vendor_id);
  hex16("product_id", id.product_id);
  if (cfg.contains("serial")) {
    if (!cfg["serial"].is_string())
      throw DeviceError(ErrorKind::invalid_setting, device,
                        "devices." + device + ".serial: expected a string", "serial");
    id.serial = cfg["serial"];
  }
  return id;
}

RigController::RigController(std::unique_ptr<UsbTransport> transport, std::chrono::milliseconds timeout,
                             int lost_after_timeouts)
    : transport_(std::move(transport)), timeout_(timeout), lost_after_timeouts_(lost_after_timeouts) {
  transport_->set_hotplug_handler([this](bool arrived) {
    std::lock_guard lk(m_);
    if (!arrived && state_ == State::ready) {
      state_ = State::lost;
      ++counters_.unplugs;
    }
  });
}

RigController::~RigController() {
  transport_->set_hotplug_handler({});
  disconnect();
}

std::lock_guard<std::mutex> RigController::lock_before_edge_waits() const {
  ++requests_waiting_;
  m_.lock();
  --requests_waiting_;
  return std::lock_guard<std::mutex>(m_, std::adopt_lock);
}

RigController::State RigController::state() const {
  std::lock_guard lk(m_);
  return state_;
}

const char* RigController::to_string(State s) {
  switch (s) {
    case State::disconnected:
      return "disconnected";
    case State::ready:
      return "ready";
    case State::lost:
      return "lost";
  }
  return "unknown";
}

HelloReply RigController::hello() const {
  std::lock_guard lk(m_);
  return hello_;
}

std::string RigController::endpoint() const { return transport_->describe(); }

RigCounters RigController::counters() const {
  std::lock_guard lk(m_);
  RigCounters c = counters_;
  c.crc_errors = decoder_.crc_errors();
  return c;
}

void RigController::connect(const std::string& device) {
  std::lock_guard lk(m_);
  if (state_ == State::ready) return;
  try {
    transport_->close();
    transport_->open();
  } catch (const TransportError& e) {
    state_ = State::lost;
    throw DeviceError(ErrorKind::lost, device,
                      device + ": USB rig controller " + transport_->describe() + ": " + e.what());
  }
  decoder_.clear();
  edges_.clear();
  consecutive_timeouts_ = 0;
  state_ = State::ready;  // transact_locked needs it; reverted below if the handshake fails
  try {
    const auto reply = transact_locked(device, Command::hello, PayloadWriter().u8(kProtocolVersion).take());
    PayloadReader r(reply);
    hello_ = parse_hello(r);
    if (hello_.protocol != kProtocolVersion)
      throw DeviceError(ErrorKind::unsupported, device,
                        device + ": the board speaks protocol " + std::to_string(hello_.protocol) +
                            ", psfcam speaks " + std::to_string(kProtocolVersion) + " (update the firmware)");
    sync_clock_locked(device);
    transact_locked(device, Command::coil_stop, {});  // start idle and safe
  } catch (const std::out_of_range& e) {
    state_ = State::lost;
    transport_->close();
    throw DeviceError(ErrorKind::io, device, device + ": malformed HELLO reply: " + e.what());
  } catch (const DeviceError&) {
    state_ = State::lost;
    transport_->close();
    throw;
  }
  if (ever_ready_) ++counters_.reconnects;
  ever_ready_ = true;
}

void RigController::disconnect() {
  std::lock_guard lk(m_);
  if (state_ == State::ready) {
    try {
      transact_locked("usb", Command::coil_stop, {});
    } catch (const DeviceError&) {
    }
  }
  transport_->close();
  state_ = State::disconnected;
}

void RigController::require_ready(const std::string& device) const {
  if (state_ == State::lost)
    throw DeviceError(ErrorKind::lost, device,
                      device + ": USB rig controller " + transport_->describe() +
                          " is gone (unplugged or not answering); reconnect");
  if (state_ != State::ready)
    throw DeviceError(ErrorKind::not_connected, device, device + ": USB rig controller is not connected");
}

void RigController::fail_lost(const std::string& device, const std::string& why) {
  state_ = State::lost;
  transport_->close();
  throw DeviceError(ErrorKind::lost, device,
                    device + ": USB rig controller " + transport_->describe() + " lost: " + why);
}

std::optional<Message> RigController::read_message(std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    if (auto m = decoder_.next()) return m;
    // Rounded up: the transport counts whole milliseconds, and a wait of less than one that was
    // truncated to none would never read (a 1 ms slice would read nothing at all).
    const auto left =
        std::chrono::ceil<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    if (left.count() <= 0) return std::nullopt;
    std::uint8_t buf[512];
    const std::size_t n = transport_->read(buf, sizeof buf, left);
    decoder_.feed(buf, n);
  }
}

std::vector<std::uint8_t> RigController::transact(const std::string& device, Command cmd,
                                                  const std::vector<std::uint8_t>& payload) {
  const std::lock_guard lk = lock_before_edge_waits();
  return transact_locked(device, cmd, payload);
}

std::vector<std::uint8_t> RigController::transact_locked(const std::string& device, Command cmd,
                                                         const std::vector<std::uint8_t>& payload) {
  require_ready(device);
  const std::uint16_t seq = ++seq_;
  ++counters_.requests;
  try {
    transport_->write(encode_frame({static_cast<std::uint8_t>(cmd), seq, payload}), timeout_);
    const auto deadline = std::chrono::steady_clock::now() + timeout_;
    for (;;) {
      const auto left =
          std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      auto m = left.count() > 0 ? read_message(left) : std::nullopt;
      if (!m) {
        ++counters_.timeouts;
        if (++consecutive_timeouts_ >= lost_after_timeouts_)
          fail_lost(device, std::to_string(consecutive_timeouts_) + " requests in a row unanswered");
        char code[8];
        std::snprintf(code, sizeof code, "0x%02x", static_cast<unsigned>(cmd));
        throw DeviceError(ErrorKind::timeout, device,
                          device + ": USB rig controller did not answer command " + code + " within " +
                              std::to_string(timeout_.count()) + " ms");
      }
      if (m->type == static_cast<std::uint8_t>(Event::edge)) {
        PayloadReader r(m->payload);
        try {
          edges_.push_back(parse_edge(r));
          ++counters_.events;
        } catch (const std::out_of_range&) {
        }
        continue;
      }
      if (m->type == static_cast<std::uint8_t>(Event::fault)) {
        ++counters_.events;
        continue;
      }
      if (m->type != (static_cast<std::uint8_t>(cmd) | kReplyBit) || m->seq != seq) {
        ++counters_.stale_replies;  // the late answer to a request that already timed out
        continue;
      }
      consecutive_timeouts_ = 0;
      if (m->payload.empty())
        throw DeviceError(ErrorKind::io, device, device + ": empty reply from the rig controller");
      const auto status = static_cast<Status>(m->payload[0]);
      if (status != Status::ok) {
        const ErrorKind kind = status == Status::bad_request || status == Status::out_of_range
                                   ? ErrorKind::invalid_setting
                               : status == Status::busy ? ErrorKind::busy
                                                        : ErrorKind::io;
        throw DeviceError(kind, device,
                          device + ": rig controller refused the command: " + usb::to_string(status));
      }
      return {m->payload.begin() + 1, m->payload.end()};
    }
  } catch (const TransportError& e) {
    if (e.kind == ErrorKind::lost) fail_lost(device, e.what());
    throw DeviceError(e.kind, device, device + ": " + e.what());
  }
}

void RigController::sync_clock_locked(const std::string& device) {
  // A few exchanges; the shortest round trip wins (BoardClock keeps it).
  for (int i = 0; i < 4; ++i) {
    const std::int64_t t0 = monotonic_ns();
    const auto reply = transact_locked(device, Command::time, {});
    const std::int64_t t1 = monotonic_ns();
    PayloadReader r(reply);
    clock_.add_sample(t0, t1, r.u64());
  }
}

std::optional<EdgeEvent> RigController::wait_edge(const std::string& device, std::uint8_t line,
                                                  std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    // The other devices' requests go first: a waiter that let go of the lock between its slices
    // and took it straight back would starve them (std::mutex is not fair).
    while (requests_waiting_.load() > 0 && std::chrono::steady_clock::now() < deadline)
      std::this_thread::sleep_for(std::chrono::microseconds(50));
    std::unique_lock lk(m_);
    require_ready(device);
    for (auto it = edges_.begin(); it != edges_.end(); ++it) {
      if (it->line != line) continue;
      const EdgeEvent e = *it;
      edges_.erase(it);
      return e;
    }
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    if (left.count() <= 0) return std::nullopt;
    try {
      // Short slices so requests from the other devices on this board are not held up.
      auto m = read_message(std::min(left, std::chrono::milliseconds(1)));
      if (m && m->type == static_cast<std::uint8_t>(Event::edge)) {
        PayloadReader r(m->payload);
        try {
          edges_.push_back(parse_edge(r));
          ++counters_.events;
        } catch (const std::out_of_range&) {
        }
      } else if (m) {
        ++counters_.stale_replies;
      }
    } catch (const TransportError& e) {
      if (e.kind == ErrorKind::lost) fail_lost(device, e.what());
      throw DeviceError(e.kind, device, device + ": " + e.what());
    }
  }
}

std::int64_t RigController::board_to_host_ns(std::uint64_t board_us) const {
  const std::lock_guard lk = lock_before_edge_waits();
  return clock_.to_host_ns(board_us);
}

std::shared_ptr<RigController> shared_rig_controller(const nlohmann::json& cfg, const std::string& device) {
  return shared_rig_controller(cfg, device, "", make_libusb_transport);
}

std::shared_ptr<RigController> shared_rig_controller(const nlohmann::json& cfg, const std::string& device,
                                                     const std::string& scope,
                                                     const TransportFactory& make_transport) {
  static std::mutex registry_m;
  static std::map<std::string, std::weak_ptr<RigController>> registry;
  const UsbIdentity id = parse_usb_identity(device, cfg);
  const std::string key = scope + id.key();
  std::lock_guard lk(registry_m);
  std::erase_if(registry, [](const auto& entry) { return entry.second.expired(); });  // boards let go
  if (auto existing = registry[key].lock()) return existing;
  const int timeout_ms = cfg.value("timeout_ms", 100);
  const int lost_after = cfg.value("lost_after_timeouts", 3);
  if (timeout_ms < 1 || timeout_ms > 10000)
    throw DeviceError(ErrorKind::invalid_setting, device,
                      "devices." + device + ".timeout_ms: expected 1..10000", "timeout_ms");
  auto rig = std::make_shared<RigController>(make_transport(id), std::chrono::milliseconds(timeout_ms),
                                             std::max(1, lost_after));
  registry[key] = rig;
  return rig;
}

}  // namespace psfcam::drivers::usb
