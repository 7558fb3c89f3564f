#pragma once
// USB rig controller: one microcontroller board that drives the voice-coil (a FocusActuator), the
// LCoS pattern index (an ApertureModulator) and trigger lines (a TriggerIo). The three devices share
// one RigController, which owns the link and its state machine:
//
//   disconnected --connect()--> ready --transport lost / unplugged / N timeouts--> lost
//        ^                                                                           |
//        +--------------------------------- connect() ------------------------------+
//
// Rig profile entries (the same identity in each makes them share one board):
//   "focus":    {"backend": "usb", "vendor_id": "0x1209", "product_id": "0x7070", "serial": "RIG01",
//                "max_accel_mm_s2": 2000, "park_mm": 0}
//   "aperture": {"backend": "usb", "vendor_id": "0x1209", "product_id": "0x7070"}
//   "trigger":  {"backend": "usb", "vendor_id": "0x1209", "product_id": "0x7070",
//                "lines": [{"name": "exposure", "index": 0, "output": true},
//                          {"name": "strobe", "index": 2, "output": false}]}
//   optional: "timeout_ms" (per request, default 100), "lost_after_timeouts" (default 3).

#include <atomic>
#include <chrono>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "psfcam/drivers/aperture_modulator.hpp"
#include "psfcam/drivers/device.hpp"
#include "psfcam/drivers/focus_actuator.hpp"
#include "psfcam/drivers/trigger_io.hpp"
#include "psfcam/drivers/usb/rig_protocol.hpp"

namespace psfcam::drivers::usb {

// The transport seam: bulk OUT / bulk IN of one interface. kind is `lost` (device gone),
// `timeout`, or `io`.
struct TransportError : std::runtime_error {
  TransportError(ErrorKind k, const std::string& what) : std::runtime_error(what), kind(k) {}
  ErrorKind kind;
};

class UsbTransport {
 public:
  virtual ~UsbTransport() = default;
  virtual void open() = 0;
  virtual void close() = 0;
  virtual bool is_open() const = 0;
  virtual void write(const std::vector<std::uint8_t>& bytes, std::chrono::milliseconds timeout) = 0;
  // Up to `capacity` bytes; 0 when nothing came within `timeout`.
  virtual std::size_t read(std::uint8_t* out, std::size_t capacity, std::chrono::milliseconds timeout) = 0;
  virtual std::string describe() const = 0;
  // Hot-plug: `arrived` true when the board appears, false when it leaves. Called from the
  // transport's own thread.
  virtual void set_hotplug_handler(std::function<void(bool arrived)> handler) = 0;
};

struct UsbIdentity {
  std::uint16_t vendor_id = 0x1209, product_id = 0x7070;
  std::string serial;  // empty: the first board with these ids
  std::string key() const;
};
UsbIdentity parse_usb_identity(const std::string& device, const nlohmann::json& cfg);

// libusb-1.0 transport: interface 0, bulk endpoints 0x01 (OUT) and 0x81 (IN), hot-plug callbacks
// on a libusb event thread.
std::unique_ptr<UsbTransport> make_libusb_transport(const UsbIdentity& id);

struct RigCounters {
  std::uint64_t requests = 0, timeouts = 0, stale_replies = 0, crc_errors = 0, events = 0, reconnects = 0,
                unplugs = 0;
};

class RigController {
 public:
  RigController(std::unique_ptr<UsbTransport> transport, std::chrono::milliseconds timeout,
                int lost_after_timeouts);
  ~RigController();
  RigController(const RigController&) = delete;
  RigController& operator=(const RigController&) = delete;

  enum class State { disconnected, ready, lost };
  State state() const;
  static const char* to_string(State s);

  // Opens the link, checks the protocol version (HELLO), syncs the clock, stops the coil.
  // `device` names the psfcam device asking, for the error message.
  void connect(const std::string& device);
  void disconnect();
  HelloReply hello() const;  // what the board said at the last connect()

  // One request/reply. Throws DeviceError: lost (link gone), timeout, or for a non-ok status
  // invalid_setting (bad_request/out_of_range), busy, io (fault/unknown command).
  std::vector<std::uint8_t> transact(const std::string& device, Command cmd,
                                     const std::vector<std::uint8_t>& payload);
  // Next input-edge event from the board, or nullopt after `timeout`.
  std::optional<EdgeEvent> wait_edge(const std::string& device, std::uint8_t line,
                                     std::chrono::milliseconds timeout);
  std::int64_t board_to_host_ns(std::uint64_t board_us) const;

  RigCounters counters() const;
  std::string endpoint() const;

 private:
  void require_ready(const std::string& device) const;
  // m_ for a request, ahead of wait_edge(), which yields the lock between its read slices to it.
  std::lock_guard<std::mutex> lock_before_edge_waits() const;
  [[noreturn]] void fail_lost(const std::string& device, const std::string& why);
  std::optional<Message> read_message(std::chrono::milliseconds timeout);  // events are queued
  std::vector<std::uint8_t> transact_locked(const std::string& device, Command cmd,
                                            const std::vector<std::uint8_t>& payload);
  void sync_clock_locked(const std::string& device);

  std::unique_ptr<UsbTransport> transport_;
  const std::chrono::milliseconds timeout_;
  const int lost_after_timeouts_;
  mutable std::mutex m_;
  mutable std::atomic<int> requests_waiting_{0};
  State state_ = State::disconnected;
  bool ever_ready_ = false;
  int consecutive_timeouts_ = 0;
  std::uint16_t seq_ = 0;
  FrameDecoder decoder_;
  std::deque<EdgeEvent> edges_;
  HelloReply hello_;
  BoardClock clock_;
  RigCounters counters_;
};

// One RigController per board identity, shared by the devices that name it (over libusb).
std::shared_ptr<RigController> shared_rig_controller(const nlohmann::json& cfg, const std::string& device);
// The same over another transport: `make_transport` is called once, for the first device naming a
// board; boards are keyed by `scope` and their identity, so boards of different scopes (a simulated
// board per simulated rig) are never shared with each other or with libusb's.
using TransportFactory = std::function<std::unique_ptr<UsbTransport>(const UsbIdentity&)>;
std::shared_ptr<RigController> shared_rig_controller(const nlohmann::json& cfg, const std::string& device,
                                                     const std::string& scope,
                                                     const TransportFactory& make_transport);

std::unique_ptr<FocusActuator> make_usb_focus_actuator(const std::string& name, const nlohmann::json& cfg,
                                                       std::shared_ptr<RigController> rig);
std::unique_ptr<ApertureModulator> make_usb_aperture_modulator(const std::string& name,
                                                               const nlohmann::json& cfg,
                                                               std::shared_ptr<RigController> rig);
std::unique_ptr<TriggerIo> make_usb_trigger_io(const std::string& name, const nlohmann::json& cfg,
                                               std::shared_ptr<RigController> rig);

}  // namespace psfcam::drivers::usb
