// The libmodbus transport (TCP or RTU) behind the ModbusLink seam.
#include <modbus.h>

#include <cerrno>

#include "psfcam/drivers/modbus/modbus_actuator.hpp"

namespace psfcam::drivers::modbus {
namespace {

[[noreturn]] void bad(const std::string& device, const std::string& field, const std::string& expected) {
  throw DeviceError(ErrorKind::invalid_setting, device,
                    "devices." + device + "." + field + ": expected " + expected, field);
}

class LibmodbusLink final : public ModbusLink {
 public:
  LibmodbusLink(const std::string& device, const nlohmann::json& cfg) {
    transport_ = cfg.value("transport", std::string("tcp"));
    if (transport_ == "tcp") {
      host_ = cfg.value("host", std::string("127.0.0.1"));
      if (cfg.contains("port") &&
          (!cfg["port"].is_number_integer() || cfg["port"].get<int>() < 1 || cfg["port"].get<int>() > 65535))
        bad(device, "port", "a TCP port 1..65535");
      port_ = cfg.value("port", 502);
    } else if (transport_ == "rtu") {
      if (!cfg.contains("device") || !cfg["device"].is_string())
        bad(device, "device", "a serial device path");
      serial_ = cfg["device"];
      baud_ = cfg.value("baud", 115200);
      const std::string parity = cfg.value("parity", std::string("N"));
      if (parity != "N" && parity != "E" && parity != "O") bad(device, "parity", "\"N\", \"E\" or \"O\"");
      parity_ = parity[0];
      data_bits_ = cfg.value("data_bits", 8);
      stop_bits_ = cfg.value("stop_bits", 1);
    } else {
      bad(device, "transport", "\"tcp\" or \"rtu\"");
    }
    unit_id_ = cfg.value("unit_id", 1);
    if (unit_id_ < 0 || unit_id_ > 247) bad(device, "unit_id", "0..247");
    timeout_ms_ = cfg.value("timeout_ms", 100);
    if (timeout_ms_ < 1 || timeout_ms_ > 60000) bad(device, "timeout_ms", "1..60000 ms");
  }
  ~LibmodbusLink() override { close(); }

  void open() override {
    close();
    ctx_ = transport_ == "tcp" ? modbus_new_tcp(host_.c_str(), port_)
                               : modbus_new_rtu(serial_.c_str(), baud_, parity_, data_bits_, stop_bits_);
    if (!ctx_) throw LinkError(errno, "cannot create a Modbus context for " + describe_endpoint());
    modbus_set_slave(ctx_, unit_id_);
    modbus_set_response_timeout(ctx_, static_cast<std::uint32_t>(timeout_ms_ / 1000),
                                static_cast<std::uint32_t>((timeout_ms_ % 1000) * 1000));
    if (modbus_connect(ctx_) != 0) {
      const int err = errno;
      close();
      throw LinkError(err, "cannot connect to " + describe_endpoint() + ": " + modbus_strerror(err));
    }
  }
  void close() override {
    if (!ctx_) return;
    modbus_close(ctx_);
    modbus_free(ctx_);
    ctx_ = nullptr;
  }
  bool is_open() const override { return ctx_ != nullptr; }

  void read(RegisterTable table, int address, int count, std::uint16_t* out) override {
    require_open();
    const int rc = table == RegisterTable::input ? modbus_read_input_registers(ctx_, address, count, out)
                                                 : modbus_read_registers(ctx_, address, count, out);
    if (rc != count) fail("reading", address, count);
  }
  void write(int address, int count, const std::uint16_t* values) override {
    require_open();
    const int rc = count == 1 ? modbus_write_register(ctx_, address, values[0])
                              : modbus_write_registers(ctx_, address, count, values);
    if (rc != (count == 1 ? 1 : count)) fail("writing", address, count);
  }
  std::string describe_endpoint() const override {
    if (transport_ == "tcp")
      return "modbus-tcp://" + host_ + ":" + std::to_string(port_) + " unit " + std::to_string(unit_id_);
    return "modbus-rtu://" + serial_ + "@" + std::to_string(baud_) + " unit " + std::to_string(unit_id_);
  }

 private:
  void require_open() {
    if (!ctx_) throw LinkError(ENOTCONN, describe_endpoint() + " is not open");
    // The answer to a request that timed out may still arrive; drop it before the next request
    // so it is not taken for the next answer.
    if (late_answer_possible_) {
      modbus_flush(ctx_);
      late_answer_possible_ = false;
    }
  }
  [[noreturn]] void fail(const char* what, int address, int count) {
    const int err = errno;
    // A half-read answer leaves bytes in flight; drop them so the next request starts clean.
    if (err == ETIMEDOUT || err == EMBBADDATA || err == EMBBADCRC) {
      modbus_flush(ctx_);
      late_answer_possible_ = true;
    }
    throw LinkError(err, std::string(what) + " " + std::to_string(count) + " register(s) at " +
                             std::to_string(address) + " on " + describe_endpoint() + ": " +
                             modbus_strerror(err));
  }

  modbus_t* ctx_ = nullptr;
  std::string transport_, host_, serial_;
  int port_ = 502, baud_ = 115200, data_bits_ = 8, stop_bits_ = 1, unit_id_ = 1, timeout_ms_ = 100;
  char parity_ = 'N';
  bool late_answer_possible_ = false;
};

}  // namespace

std::unique_ptr<ModbusLink> make_libmodbus_link(const std::string& device, const nlohmann::json& cfg) {
  return std::make_unique<LibmodbusLink>(device, cfg);
}

ErrorKind classify_link_error(int errnum) {
  switch (errnum) {
    case ETIMEDOUT:
      return ErrorKind::timeout;
    case ECONNRESET:
    case ECONNREFUSED:
    case ECONNABORTED:
    case EPIPE:
    case ENOTCONN:
    case EBADF:
    case EHOSTUNREACH:
    case ENETUNREACH:
    case ENOENT:
    case ENODEV:
    case EIO:
      return ErrorKind::lost;
    case EMBXSBUSY:
      return ErrorKind::busy;
    default:
      return ErrorKind::io;  // Modbus exceptions, CRC and framing errors
  }
}

}  // namespace psfcam::drivers::modbus
