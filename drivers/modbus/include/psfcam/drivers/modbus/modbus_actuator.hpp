#pragma once
// Modbus (RTU or TCP) focus actuator: a motion controller whose registers are described in the rig
// profile, so one driver fits controllers with different register maps.
//
// Rig profile entry (every key but the transport has a default; see docs/hardware.md):
//   "focus": {"backend": "modbus", "transport": "tcp", "host": "192.168.1.30", "port": 502, "unit_id": 1,
//             (or "transport": "rtu", "device": "/dev/ttyUSB0", "baud": 115200, "parity": "N",
//              "data_bits": 8, "stop_bits": 1)
//             "timeout_ms": 100, "poll_ms": 5, "word_order": "high_first",
//             "scale": {"position_counts_per_mm": 1000, "velocity_counts_per_mm_s": 1000,
//                       "accel_counts_per_mm_s2": 1000},
//             "registers": {"target_position": {"address": 0, "type": "int32"}, ...},
//             "commands": {"start": 1, "stop": 2, "clear_fault": 3},
//             "status_bits": {"moving": 0, "fault": 1},
//             "min_mm": 0, "max_mm": 2, "max_speed_mm_s": 20, "max_accel_mm_s2": 500, "park_mm": 0}

#include <cstdint>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "psfcam/drivers/focus_actuator.hpp"

namespace psfcam::drivers::modbus {

enum class RegisterType { u16, i16, u32, i32, f32 };
enum class RegisterTable { holding, input };
enum class WordOrder { high_first, low_first };

struct RegisterSpec {
  int address = -1;  // -1: the controller has no such register
  RegisterType type = RegisterType::u16;
  RegisterTable table = RegisterTable::holding;
  bool present() const { return address >= 0; }
  int words() const { return type == RegisterType::u16 || type == RegisterType::i16 ? 1 : 2; }
};

// What the driver needs from a controller. target_position, command and actual_position are
// required; the others may be absent (address -1) when the controller has no such register.
struct RegisterMap {
  RegisterSpec target_position{0, RegisterType::i32};
  RegisterSpec velocity{2, RegisterType::u32};
  RegisterSpec acceleration{4, RegisterType::u32};
  RegisterSpec command{6, RegisterType::u16};
  RegisterSpec status{7, RegisterType::u16};
  RegisterSpec actual_position{8, RegisterType::i32};
  RegisterSpec fault_code{10, RegisterType::u16};
  std::uint16_t start_command = 1, stop_command = 2, clear_fault_command = 3;
  int moving_bit = 0, fault_bit = 1;
  WordOrder word_order = WordOrder::high_first;
  // Controller units per millimetre (counts), per mm/s and per mm/s².
  double position_counts_per_mm = 1000, velocity_counts_per_mm_s = 1000, accel_counts_per_mm_s2 = 1000;
};

// Parses "registers", "commands", "status_bits", "word_order" and "scale" of the rig-profile entry;
// throws DeviceError(invalid_setting) naming the offending field.
RegisterMap parse_register_map(const std::string& device, const nlohmann::json& cfg);

// Raw register words ↔ engineering value (already in controller units; scaling is separate).
std::vector<std::uint16_t> encode_register(double value, const RegisterSpec& spec, WordOrder order);
double decode_register(const std::uint16_t* words, const RegisterSpec& spec, WordOrder order);

// The transport seam: the few libmodbus calls the actuator makes. Errors are reported as
// LinkError carrying the errno libmodbus set (a Modbus exception is MODBUS_ENOBASE + code).
struct LinkError : std::runtime_error {
  LinkError(int err, const std::string& what) : std::runtime_error(what), errnum(err) {}
  int errnum;
};

class ModbusLink {
 public:
  virtual ~ModbusLink() = default;
  virtual void open() = 0;
  virtual void close() = 0;
  virtual bool is_open() const = 0;
  virtual void read(RegisterTable table, int address, int count, std::uint16_t* out) = 0;
  virtual void write(int address, int count, const std::uint16_t* values) = 0;
  virtual std::string describe_endpoint() const = 0;
};

// libmodbus over TCP or RTU, from the rig-profile entry.
std::unique_ptr<ModbusLink> make_libmodbus_link(const std::string& device, const nlohmann::json& cfg);

// How a LinkError is reported to the daemon.
ErrorKind classify_link_error(int errnum);

std::unique_ptr<FocusActuator> make_modbus_focus_actuator(const std::string& name, const nlohmann::json& cfg);
// Same, over a given link (tests use a fake transport).
std::unique_ptr<FocusActuator> make_modbus_focus_actuator(const std::string& name, const nlohmann::json& cfg,
                                                          std::unique_ptr<ModbusLink> link);

}  // namespace psfcam::drivers::modbus
