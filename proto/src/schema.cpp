#include "psfcam/proto/schema.hpp"

#include <cmath>
#include <sstream>

namespace psfcam::proto {
namespace {

std::string type_of(const nlohmann::json& v) {
  switch (v.type()) {
    case nlohmann::json::value_t::null:
      return "null";
    case nlohmann::json::value_t::boolean:
      return "boolean";
    case nlohmann::json::value_t::number_integer:
    case nlohmann::json::value_t::number_unsigned:
      return "integer";
    case nlohmann::json::value_t::number_float:
      return "number";
    case nlohmann::json::value_t::string:
      return "string";
    case nlohmann::json::value_t::array:
      return "array";
    case nlohmann::json::value_t::object:
      return "object";
    default:
      return "unknown";
  }
}

bool matches_type(const std::string& want, const nlohmann::json& v) {
  if (want == "number") return v.is_number();
  if (want == "integer") {
    if (v.is_number_integer()) return true;
    if (v.is_number_float()) {
      const double d = v.get<double>();
      return std::isfinite(d) && d == std::floor(d) && std::abs(d) < 9.0e15;
    }
    return false;
  }
  return type_of(v) == want;
}

std::string short_repr(const nlohmann::json& v) {
  std::string s = v.dump();
  if (s.size() > 40) s = s.substr(0, 37) + "...";
  return s;
}

std::string join(const std::string& path, const std::string& key) {
  return path.empty() ? key : path + "." + key;
}

std::string fmt_num(double x) {
  std::ostringstream os;
  os << x;
  return os.str();
}

}  // namespace

std::optional<SchemaViolation> validate(const nlohmann::json& schema, const nlohmann::json& value,
                                        const std::string& path) {
  const std::string where = path.empty() ? "value" : path;
  if (!schema.is_object()) return std::nullopt;
  if (auto it = schema.find("type"); it != schema.end()) {
    bool ok = false;
    std::string wanted;
    if (it->is_string()) {
      ok = matches_type(it->get<std::string>(), value);
      wanted = it->get<std::string>();
    } else if (it->is_array()) {
      for (const auto& t : *it) {
        ok = ok || matches_type(t.get<std::string>(), value);
        wanted += (wanted.empty() ? "" : " or ") + t.get<std::string>();
      }
    }
    if (!ok) return SchemaViolation{where, "expected " + wanted + ", got " + type_of(value)};
  }
  if (auto it = schema.find("enum"); it != schema.end()) {
    bool ok = false;
    for (const auto& e : *it) ok = ok || e == value;
    if (!ok) {
      std::string list;
      for (const auto& e : *it) list += (list.empty() ? "" : ", ") + e.dump();
      return SchemaViolation{where, "expected one of " + list + ", got " + short_repr(value)};
    }
  }
  if (value.is_number()) {
    const double x = value.get<double>();
    if (!std::isfinite(x)) return SchemaViolation{where, "expected a finite number"};
    if (auto it = schema.find("minimum"); it != schema.end() && x < it->get<double>())
      return SchemaViolation{where, "must be >= " + fmt_num(it->get<double>()) + ", got " + fmt_num(x)};
    if (auto it = schema.find("maximum"); it != schema.end() && x > it->get<double>())
      return SchemaViolation{where, "must be <= " + fmt_num(it->get<double>()) + ", got " + fmt_num(x)};
    if (auto it = schema.find("exclusiveMinimum"); it != schema.end() && x <= it->get<double>())
      return SchemaViolation{where, "must be > " + fmt_num(it->get<double>()) + ", got " + fmt_num(x)};
    if (auto it = schema.find("exclusiveMaximum"); it != schema.end() && x >= it->get<double>())
      return SchemaViolation{where, "must be < " + fmt_num(it->get<double>()) + ", got " + fmt_num(x)};
  }
  if (value.is_string()) {
    const auto n = value.get_ref<const std::string&>().size();
    if (auto it = schema.find("minLength"); it != schema.end() && n < it->get<std::size_t>())
      return SchemaViolation{where, "must have at least " + it->dump() + " characters"};
    if (auto it = schema.find("maxLength"); it != schema.end() && n > it->get<std::size_t>())
      return SchemaViolation{where, "must have at most " + it->dump() + " characters"};
  }
  if (value.is_array()) {
    if (auto it = schema.find("minItems"); it != schema.end() && value.size() < it->get<std::size_t>())
      return SchemaViolation{
          where, "must have at least " + it->dump() + " items, got " + std::to_string(value.size())};
    if (auto it = schema.find("maxItems"); it != schema.end() && value.size() > it->get<std::size_t>())
      return SchemaViolation{
          where, "must have at most " + it->dump() + " items, got " + std::to_string(value.size())};
    if (auto it = schema.find("items"); it != schema.end()) {
      for (std::size_t i = 0; i < value.size(); ++i)
        if (auto v = validate(*it, value[i], where + "[" + std::to_string(i) + "]")) return v;
    }
  }
  if (value.is_object()) {
    const auto props = schema.value("properties", nlohmann::json::object());
    if (auto it = schema.find("required"); it != schema.end()) {
      for (const auto& r : *it)
        if (!value.contains(r.get<std::string>()))
          return SchemaViolation{join(path, r.get<std::string>()), "is required"};
    }
    const bool closed = schema.contains("additionalProperties") &&
                        schema["additionalProperties"].is_boolean() &&
                        !schema["additionalProperties"].get<bool>();
    for (const auto& [k, v] : value.items()) {
      if (auto p = props.find(k); p != props.end()) {
        if (auto bad = validate(*p, v, join(path, k))) return bad;
      } else if (closed) {
        std::string known;
        for (const auto& [pk, pv] : props.items()) known += (known.empty() ? "" : ", ") + pk;
        return SchemaViolation{join(path, k), "unknown field (expected one of: " + known + ")"};
      }
    }
  }
  return std::nullopt;
}

nlohmann::json apply_defaults(const nlohmann::json& schema, const nlohmann::json& value) {
  nlohmann::json out = value;
  if (!schema.is_object() || !out.is_object()) return out;
  const auto props = schema.value("properties", nlohmann::json::object());
  for (const auto& [k, p] : props.items()) {
    if (!out.contains(k)) {
      if (p.contains("default"))
        out[k] = p["default"];
      else if (p.value("type", "") == "object" && p.contains("properties") && !p.contains("required")) {
        // An optional section appears only when it has defaults to carry.
        nlohmann::json filled = apply_defaults(p, nlohmann::json::object());
        if (!filled.empty()) out[k] = filled;
      }
    } else if (out[k].is_object()) {
      out[k] = apply_defaults(p, out[k]);
    }
  }
  return out;
}

}  // namespace psfcam::proto
