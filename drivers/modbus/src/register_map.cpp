// Register map of a Modbus motion controller: parsing from the rig profile and word encoding.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

#include "psfcam/drivers/modbus/modbus_actuator.hpp"

namespace psfcam::drivers::modbus {
namespace {

[[noreturn]] void bad(const std::string& device, const std::string& field, const std::string& expected) {
  throw DeviceError(ErrorKind::invalid_setting, device,
                    "devices." + device + "." + field + ": expected " + expected, field);
}

RegisterType type_from(const std::string& device, const std::string& field, const nlohmann::json& v) {
  if (!v.is_string()) bad(device, field, "one of uint16, int16, uint32, int32, float32");
  const std::string s = v;
  if (s == "uint16") return RegisterType::u16;
  if (s == "int16") return RegisterType::i16;
  if (s == "uint32") return RegisterType::u32;
  if (s == "int32") return RegisterType::i32;
  if (s == "float32") return RegisterType::f32;
  bad(device, field, "one of uint16, int16, uint32, int32, float32 (got '" + s + "')");
}

void parse_spec(const std::string& device, const nlohmann::json& regs, const char* key, RegisterSpec& spec,
                bool required) {
  const std::string field = std::string("registers.") + key;
  if (!regs.contains(key)) return;  // keep the default
  const auto& r = regs[key];
  if (r.is_null()) {
    if (required) bad(device, field, "a register (this one is required)");
    spec.address = -1;
    return;
  }
  if (!r.is_object() || !r.contains("address") || !r["address"].is_number_integer() ||
      r["address"].get<int>() < 0 || r["address"].get<int>() > 65535)
    bad(device, field, "{\"address\": 0..65535, \"type\": ..., \"table\": \"holding\"|\"input\"}");
  spec.address = r["address"].get<int>();
  if (r.contains("type")) spec.type = type_from(device, field + ".type", r["type"]);
  if (r.contains("table")) {
    if (r["table"] == "holding")
      spec.table = RegisterTable::holding;
    else if (r["table"] == "input")
      spec.table = RegisterTable::input;
    else
      bad(device, field + ".table", "\"holding\" or \"input\"");
  }
}

double positive(const std::string& device, const nlohmann::json& j, const char* key,
                const std::string& prefix, double fallback) {
  if (!j.contains(key)) return fallback;
  if (!j[key].is_number() || !(j[key].get<double>() > 0)) bad(device, prefix + key, "a positive number");
  return j[key].get<double>();
}

}  // namespace

RegisterMap parse_register_map(const std::string& device, const nlohmann::json& cfg) {
  RegisterMap m;
  const auto regs = cfg.value("registers", nlohmann::json::object());
  if (!regs.is_object()) bad(device, "registers", "an object");
  for (const auto& [k, v] : regs.items()) {
    static const char* known[] = {"target_position", "velocity",        "acceleration", "command",
                                  "status",          "actual_position", "fault_code"};
    bool ok = false;
    for (const char* n : known) ok = ok || k == n;
    if (!ok)
      bad(device, "registers." + k,
          "one of target_position, velocity, acceleration, command, status, actual_position, fault_code");
    (void)v;
  }
  parse_spec(device, regs, "target_position", m.target_position, true);
  parse_spec(device, regs, "velocity", m.velocity, false);
  parse_spec(device, regs, "acceleration", m.acceleration, false);
  parse_spec(device, regs, "command", m.command, true);
  parse_spec(device, regs, "status", m.status, false);
  parse_spec(device, regs, "actual_position", m.actual_position, true);
  parse_spec(device, regs, "fault_code", m.fault_code, false);
  for (const RegisterSpec* w : {&m.target_position, &m.velocity, &m.acceleration, &m.command})
    if (w->present() && w->table == RegisterTable::input)
      bad(device, "registers",
          "written registers (target_position, velocity, acceleration, command) in the holding table");

  const auto cmds = cfg.value("commands", nlohmann::json::object());
  auto cmd = [&](const char* key, std::uint16_t& out) {
    if (!cmds.contains(key)) return;
    if (!cmds[key].is_number_integer() || cmds[key].get<int>() < 0 || cmds[key].get<int>() > 65535)
      bad(device, std::string("commands.") + key, "an integer 0..65535");
    out = static_cast<std::uint16_t>(cmds[key].get<int>());
  };
  cmd("start", m.start_command);
  cmd("stop", m.stop_command);
  cmd("clear_fault", m.clear_fault_command);

  const auto bits = cfg.value("status_bits", nlohmann::json::object());
  auto bit = [&](const char* key, int& out) {
    if (!bits.contains(key)) return;
    if (!bits[key].is_number_integer() || bits[key].get<int>() < 0 || bits[key].get<int>() > 15)
      bad(device, std::string("status_bits.") + key, "a bit number 0..15");
    out = bits[key].get<int>();
  };
  bit("moving", m.moving_bit);
  bit("fault", m.fault_bit);

  if (cfg.contains("word_order")) {
    if (cfg["word_order"] == "high_first")
      m.word_order = WordOrder::high_first;
    else if (cfg["word_order"] == "low_first")
      m.word_order = WordOrder::low_first;
    else
      bad(device, "word_order", "\"high_first\" or \"low_first\"");
  }
  const auto scale = cfg.value("scale", nlohmann::json::object());
  m.position_counts_per_mm =
      positive(device, scale, "position_counts_per_mm", "scale.", m.position_counts_per_mm);
  m.velocity_counts_per_mm_s =
      positive(device, scale, "velocity_counts_per_mm_s", "scale.", m.velocity_counts_per_mm_s);
  m.accel_counts_per_mm_s2 =
      positive(device, scale, "accel_counts_per_mm_s2", "scale.", m.accel_counts_per_mm_s2);
  return m;
}

std::vector<std::uint16_t> encode_register(double value, const RegisterSpec& spec, WordOrder order) {
  std::uint32_t raw = 0;
  switch (spec.type) {
    case RegisterType::u16:
      return {static_cast<std::uint16_t>(std::clamp(std::lround(value), 0L, 65535L))};
    case RegisterType::i16:
      return {static_cast<std::uint16_t>(
          static_cast<std::int16_t>(std::clamp(std::lround(value), -32768L, 32767L)))};
    case RegisterType::u32:
      raw = static_cast<std::uint32_t>(std::clamp<long long>(std::llround(value), 0, 0xFFFFFFFFLL));
      break;
    case RegisterType::i32:
      raw = static_cast<std::uint32_t>(
          static_cast<std::int32_t>(std::clamp<long long>(std::llround(value), INT32_MIN, INT32_MAX)));
      break;
    case RegisterType::f32: {
      const float f = static_cast<float>(value);
      std::memcpy(&raw, &f, sizeof raw);
      break;
    }
  }
  const auto hi = static_cast<std::uint16_t>(raw >> 16), lo = static_cast<std::uint16_t>(raw & 0xFFFF);
  if (order == WordOrder::high_first) return {hi, lo};
  return {lo, hi};
}

double decode_register(const std::uint16_t* words, const RegisterSpec& spec, WordOrder order) {
  switch (spec.type) {
    case RegisterType::u16:
      return words[0];
    case RegisterType::i16:
      return static_cast<std::int16_t>(words[0]);
    default:
      break;
  }
  const std::uint32_t hi = order == WordOrder::high_first ? words[0] : words[1];
  const std::uint32_t lo = order == WordOrder::high_first ? words[1] : words[0];
  const std::uint32_t raw = (hi << 16) | lo;
  if (spec.type == RegisterType::u32) return raw;
  if (spec.type == RegisterType::i32) return static_cast<std::int32_t>(raw);
  float f;
  std::memcpy(&f, &raw, sizeof f);
  return f;
}

}  // namespace psfcam::drivers::modbus
