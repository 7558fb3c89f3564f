// Modbus focus actuator: writes acceleration, cruise velocity and target into the controller's
// registers and starts the move; the controller runs the trapezoid itself (constant velocity in the
// cruise phase, which is what the focal sweep needs). Position readback is a register read; its
// timestamp is the midpoint of the request, the best estimate of when the controller sampled it.
//
// Safety: a link that fails is closed, opened once more and sent the stop command before the
// error is reported; connect() always sends stop first, so the actuator is never left moving
// by a lost link or a restarted daemon.
#include "psfcam/drivers/modbus/modbus_actuator.hpp"

#include <modbus.h>

#include <algorithm>
#include <cmath>
#include <mutex>
#include <thread>

namespace psfcam::drivers::modbus {
namespace {

const char* exception_name(int code) {
  switch (code) {
    case MODBUS_EXCEPTION_ILLEGAL_FUNCTION:
      return "illegal function";
    case MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS:
      return "illegal data address";
    case MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE:
      return "illegal data value";
    case MODBUS_EXCEPTION_SLAVE_OR_SERVER_FAILURE:
      return "server device failure";
    case MODBUS_EXCEPTION_ACKNOWLEDGE:
      return "acknowledge";
    case MODBUS_EXCEPTION_SLAVE_OR_SERVER_BUSY:
      return "server device busy";
    case MODBUS_EXCEPTION_GATEWAY_PATH:
      return "gateway path unavailable";
    case MODBUS_EXCEPTION_GATEWAY_TARGET:
      return "gateway target failed to respond";
    default:
      return "unknown exception";
  }
}

double number_or(const std::string& device, const nlohmann::json& cfg, const char* key, double fallback) {
  if (!cfg.contains(key)) return fallback;
  if (!cfg[key].is_number())
    throw DeviceError(ErrorKind::invalid_setting, device,
                      std::string("devices.") + device + "." + key + ": expected a number", key);
  return cfg[key].get<double>();
}

class ModbusFocusActuator final : public FocusActuator {
 public:
  ModbusFocusActuator(const std::string& name, const nlohmann::json& cfg, std::unique_ptr<ModbusLink> link)
      : FocusActuator(name), map_(parse_register_map(name, cfg)), link_(std::move(link)) {
    model_ = cfg.value("model", std::string("Modbus motion controller"));
    limits_.min_mm = number_or(name, cfg, "min_mm", 0.0);
    limits_.max_mm = number_or(name, cfg, "max_mm", 1.0);
    limits_.max_speed_mm_s = number_or(name, cfg, "max_speed_mm_s", 10.0);
    limits_.max_accel_mm_s2 = number_or(name, cfg, "max_accel_mm_s2", 500.0);
    limits_.latency_ms = number_or(name, cfg, "latency_ms", 2.0);
    limits_.position_noise_mm = 1.0 / map_.position_counts_per_mm;  // one count
    limits_.park_mm = number_or(name, cfg, "park_mm", limits_.min_mm);
    if (!(limits_.max_mm > limits_.min_mm))
      throw DeviceError(ErrorKind::invalid_setting, name, "devices." + name + ".max_mm: expected > min_mm",
                        "max_mm");
    if (!(limits_.park_mm >= limits_.min_mm && limits_.park_mm <= limits_.max_mm))
      throw DeviceError(ErrorKind::invalid_setting, name,
                        "devices." + name + ".park_mm: expected inside the travel", "park_mm");
    poll_ms_ = static_cast<int>(number_or(name, cfg, "poll_ms", 5));
    lost_after_timeouts_ = static_cast<int>(number_or(name, cfg, "lost_after_timeouts", 3));
    in_position_mm_ = number_or(name, cfg, "in_position_mm", 2.0 / map_.position_counts_per_mm);
    start_grace_ms_ = number_or(name, cfg, "start_grace_ms", std::max(20.0, 10 * limits_.latency_ms));
    target_mm_ = limits_.park_mm;
  }
  ~ModbusFocusActuator() override {
    try {
      disconnect();
    } catch (...) {
    }
  }

  std::string backend() const override { return "modbus"; }

  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    return {{"backend", "modbus"},
            {"model", model_},
            {"kind", kind()},
            {"endpoint", link_->describe_endpoint()},
            {"capabilities", {"move_to", "readback", "stop", "park", "constant_velocity", "fault_code"}},
            {"limits",
             {{"min_mm", limits_.min_mm},
              {"max_mm", limits_.max_mm},
              {"max_speed_mm_s", limits_.max_speed_mm_s},
              {"max_accel_mm_s2", limits_.max_accel_mm_s2},
              {"latency_ms", limits_.latency_ms},
              {"position_noise_mm", limits_.position_noise_mm},
              {"park_mm", limits_.park_mm}}},
            {"counters",
             {{"moves", moves_},
              {"readbacks", readbacks_},
              {"timeouts", timeouts_},
              {"exceptions", exceptions_},
              {"reconnects", reconnects_},
              {"stops_on_loss", stops_on_loss_}}},
            {"last_fault_code", last_fault_code_},
            {"connected", connected_},
            {"last_error", last_error_}};
  }

  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return {{"position_mm", last_position_mm_}, {"target_mm", target_mm_}, {"speed_mm_s", speed_mm_s_}};
  }

  void set(const nlohmann::json& s) override {
    if (!s.is_object())
      throw DeviceError(ErrorKind::invalid_setting, name(), "settings: expected an object", "settings");
    for (const auto& [k, v] : s.items()) {
      if (k != "target_mm" && k != "speed_mm_s")
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          k + ": unknown setting (known: target_mm, speed_mm_s)", k);
      if (!v.is_number()) throw DeviceError(ErrorKind::invalid_setting, name(), k + ": expected a number", k);
    }
    const double speed = s.value("speed_mm_s", limits_.max_speed_mm_s);
    check_move(s.value("target_mm", target_mm_), speed);
    if (s.contains("target_mm")) move_to(s["target_mm"].get<double>(), speed);
  }

  void connect() override {
    std::lock_guard lk(m_);
    try {
      link_->open();
      write_value(map_.command, map_.stop_command);  // start idle and safe
    } catch (const LinkError& e) {
      link_->close();
      connected_ = false;
      last_error_ = e.what();
      // Refused or unreachable: still lost. An open link that does not answer: a timeout.
      const ErrorKind kind =
          classify_link_error(e.errnum) == ErrorKind::timeout ? ErrorKind::timeout : ErrorKind::lost;
      throw DeviceError(kind, name(), name() + ": " + e.what());
    }
    if (ever_connected_) ++reconnects_;
    ever_connected_ = true;
    connected_ = true;
    consecutive_timeouts_ = 0;
    last_error_.clear();
  }

  void disconnect() override {
    std::lock_guard lk(m_);
    if (connected_ && link_->is_open()) {
      try {
        write_value(map_.command, map_.stop_command);
      } catch (const LinkError&) {
      }
    }
    link_->close();
    connected_ = false;
  }

  bool connected() const override {
    std::lock_guard lk(m_);
    return connected_;
  }

  ActuatorLimits limits() const override { return limits_; }

  void move_to(double target_mm, double speed_mm_s) override {
    check_move(target_mm, speed_mm_s);
    std::lock_guard lk(m_);
    io([&] {
      if (map_.acceleration.present())
        write_value(map_.acceleration, limits_.max_accel_mm_s2 * map_.accel_counts_per_mm_s2);
      if (map_.velocity.present()) write_value(map_.velocity, speed_mm_s * map_.velocity_counts_per_mm_s);
      write_value(map_.target_position, target_mm * map_.position_counts_per_mm);
      write_value(map_.command, map_.start_command);
    });
    target_mm_ = target_mm;
    speed_mm_s_ = speed_mm_s;
    start_pending_ = true;
    start_ns_ = monotonic_ns();
    ++moves_;
  }

  void wait_idle(std::chrono::milliseconds timeout) override {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      if (!moving()) return;
      if (std::chrono::steady_clock::now() >= deadline)
        throw DeviceError(ErrorKind::timeout, name(),
                          name() + ": move to " + get()["target_mm"].dump() + " mm did not finish within " +
                              std::to_string(timeout.count()) + " ms");
      std::this_thread::sleep_for(std::chrono::milliseconds(poll_ms_));
    }
  }

  PositionSample position() override {
    std::lock_guard lk(m_);
    PositionSample p;
    io([&] {
      const std::int64_t t0 = monotonic_ns();
      p.position_mm = read_value(map_.actual_position) / map_.position_counts_per_mm;
      const std::int64_t t1 = monotonic_ns();
      p.host_monotonic_ns = t0 + (t1 - t0) / 2;
      p.moving = moving_locked(p.position_mm);
    });
    ++readbacks_;
    last_position_mm_ = p.position_mm;
    return p;
  }

  bool moving() override {
    std::lock_guard lk(m_);
    bool m = false;
    io([&] {
      const double pos =
          map_.status.present() ? 0.0 : read_value(map_.actual_position) / map_.position_counts_per_mm;
      m = moving_locked(pos);
    });
    return m;
  }

  void stop() override {
    std::lock_guard lk(m_);
    io([&] { write_value(map_.command, map_.stop_command); });
    start_pending_ = false;
  }

  void park() override {
    move_to(limits_.park_mm, limits_.max_speed_mm_s);
    const double travel_s = (limits_.max_mm - limits_.min_mm) / limits_.max_speed_mm_s +
                            2 * limits_.max_speed_mm_s / limits_.max_accel_mm_s2;
    wait_idle(std::chrono::milliseconds(static_cast<int>(1000 + 2000 * travel_s)));
  }

 private:
  void check_move(double target_mm, double speed_mm_s) const {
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
  }

  // Status bits when the controller has a status register; else "not yet within in_position_mm".
  // A controller raises its moving bit some time after the start command (latency_ms); until it
  // has been seen, a move that is not yet on target still counts as moving.
  bool moving_locked(double position_mm) {
    if (!map_.status.present()) return std::abs(position_mm - target_mm_) > in_position_mm_;
    const auto status = static_cast<std::uint16_t>(read_value(map_.status));
    if (status & (1u << map_.fault_bit)) {
      last_fault_code_ = map_.fault_code.present() ? static_cast<int>(read_value(map_.fault_code)) : -1;
      throw DeviceError(
          ErrorKind::io, name(),
          name() + ": controller reports a fault (fault code " + std::to_string(last_fault_code_) + ")");
    }
    const bool moving = (status & (1u << map_.moving_bit)) != 0;
    if (moving) {
      start_pending_ = false;
      return true;
    }
    if (start_pending_) {
      const bool within_grace = monotonic_ns() - start_ns_ < static_cast<std::int64_t>(start_grace_ms_ * 1e6);
      const double pos = read_value(map_.actual_position) / map_.position_counts_per_mm;
      if (within_grace && std::abs(pos - target_mm_) > in_position_mm_) return true;
      start_pending_ = false;
    }
    return false;
  }

  void write_value(const RegisterSpec& spec, double value) {
    const auto words = encode_register(value, spec, map_.word_order);
    link_->write(spec.address, static_cast<int>(words.size()), words.data());
  }
  double read_value(const RegisterSpec& spec) {
    std::uint16_t words[2] = {0, 0};
    link_->read(spec.table, spec.address, spec.words(), words);
    return decode_register(words, spec, map_.word_order);
  }

  // Runs register I/O; turns link failures into DeviceErrors and handles a lost link.
  template <class F>
  void io(F&& f) {
    if (!connected_) throw DeviceError(ErrorKind::not_connected, name(), name() + " is not connected");
    try {
      f();
      consecutive_timeouts_ = 0;
    } catch (const LinkError& e) {
      ErrorKind kind = classify_link_error(e.errnum);
      std::string msg = name() + ": " + e.what();
      if (e.errnum > MODBUS_ENOBASE && e.errnum <= MODBUS_ENOBASE + MODBUS_EXCEPTION_GATEWAY_TARGET) {
        ++exceptions_;
        msg += " (Modbus exception " + std::to_string(e.errnum - MODBUS_ENOBASE) + ": " +
               exception_name(e.errnum - MODBUS_ENOBASE) + ")";
      }
      if (kind == ErrorKind::timeout) {
        ++timeouts_;
        if (++consecutive_timeouts_ >= lost_after_timeouts_) {
          kind = ErrorKind::lost;
          msg += " (" + std::to_string(consecutive_timeouts_) + " timeouts in a row: link considered lost)";
        }
      }
      last_error_ = msg;
      if (kind == ErrorKind::lost) handle_loss();
      throw DeviceError(kind, name(), msg);
    }
  }

  // One attempt to stop the actuator over a fresh link, then give the link up.
  void handle_loss() {
    connected_ = false;
    try {
      link_->close();
      link_->open();
      write_value(map_.command, map_.stop_command);
      ++stops_on_loss_;
    } catch (const LinkError&) {
    }
    link_->close();
  }

  const RegisterMap map_;
  std::unique_ptr<ModbusLink> link_;
  mutable std::mutex m_;
  ActuatorLimits limits_;
  std::string model_, last_error_;
  int poll_ms_ = 5, lost_after_timeouts_ = 3, consecutive_timeouts_ = 0, last_fault_code_ = 0;
  double in_position_mm_ = 0.002, target_mm_ = 0, speed_mm_s_ = 0, last_position_mm_ = 0;
  bool connected_ = false, ever_connected_ = false, start_pending_ = false;
  std::int64_t start_ns_ = 0;
  double start_grace_ms_ = 20;
  std::uint64_t moves_ = 0, readbacks_ = 0, timeouts_ = 0, exceptions_ = 0, reconnects_ = 0,
                stops_on_loss_ = 0;
};

}  // namespace

std::unique_ptr<FocusActuator> make_modbus_focus_actuator(const std::string& name, const nlohmann::json& cfg,
                                                          std::unique_ptr<ModbusLink> link) {
  auto a = std::make_unique<ModbusFocusActuator>(name, cfg, std::move(link));
  try {
    a->connect();  // an absent controller is reported by describe() and connected later
  } catch (const DeviceError&) {
  }
  return a;
}

std::unique_ptr<FocusActuator> make_modbus_focus_actuator(const std::string& name,
                                                          const nlohmann::json& cfg) {
  return make_modbus_focus_actuator(name, cfg, make_libmodbus_link(name, cfg));
}

}  // namespace psfcam::drivers::modbus
