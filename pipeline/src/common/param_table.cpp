#include "psfcam/pipeline/param_table.hpp"

#include <cmath>
#include <sstream>

namespace psfcam::pipeline {

double read_number(const std::string& field, const nlohmann::json& v) {
  if (v.is_number()) return v.get<double>();
  if (v.is_string()) {
    const std::string s = v.get<std::string>();
    try {
      std::size_t used = 0;
      const double x = std::stod(s, &used);
      if (used == s.size() && std::isfinite(x)) return x;
    } catch (const std::exception&) {
    }
  }
  throw PipelineError(field, field + " must be a number, got " + v.dump());
}

int read_int(const std::string& field, const nlohmann::json& v) {
  const double x = read_number(field, v);
  if (x != std::floor(x) || std::abs(x) > 1e9)
    throw PipelineError(field, field + " must be an integer, got " + v.dump());
  return static_cast<int>(x);
}

bool read_bool(const std::string& field, const nlohmann::json& v) {
  if (v.is_boolean()) return v.get<bool>();
  if (v == "true" || v == "false") return v == "true";
  throw PipelineError(field, field + " must be true or false, got " + v.dump());
}

std::string read_string(const std::string& field, const nlohmann::json& v) {
  if (v.is_string()) return v.get<std::string>();
  throw PipelineError(field, field + " must be a string, got " + v.dump());
}

void check_known_keys(const nlohmann::json& params, const std::string& mode,
                      const std::vector<std::string>& known) {
  if (params.is_null()) return;
  if (!params.is_object()) throw PipelineError("params", mode + " parameters must be a JSON object");
  for (const auto& [key, v] : params.items()) {
    bool ok = false;
    for (const auto& k : known) ok = ok || k == key;
    if (ok) continue;
    std::string list;
    for (const auto& k : known) list += (list.empty() ? "" : ", ") + k;
    throw PipelineError("params." + key,
                        "unknown " + mode + " parameter '" + key + "' (known: " + list + ")");
  }
}

bool Range::contains(double x) const {
  if (or_off && x == 0.0) return true;
  if (!std::isfinite(x)) return false;
  if (min_open ? !(x > min) : !(x >= min)) return false;
  if (max_open ? !(x < max) : !(x <= max)) return false;
  return !odd || (x == std::floor(x) && std::fmod(std::abs(x), 2.0) == 1.0);
}

namespace {
std::string num(double x) {
  std::ostringstream s;
  s << x;
  return s.str();
}
}  // namespace

std::string Range::text() const {
  std::string t;
  const bool has_min = std::isfinite(min), has_max = std::isfinite(max);
  if (has_min && has_max)
    t = std::string(min_open ? "(" : "[") + num(min) + ", " + num(max) + (max_open ? ")" : "]");
  else if (has_min)
    t = std::string(min_open ? "> " : "≥ ") + num(min);
  else if (has_max)
    t = std::string(max_open ? "< " : "≤ ") + num(max);
  else
    t = "any";
  if (odd) t += ", odd";
  if (or_off) t = "0 (off) or " + t;
  return t;
}

Range at_least(double lo) { return Range{lo}; }
Range above(double lo) {
  Range r{lo};
  r.min_open = true;
  return r;
}
Range between(double lo, double hi) { return Range{lo, hi}; }
Range odd_at_least(double lo) {
  Range r{lo};
  r.odd = true;
  return r;
}
Range any_number() { return Range{}; }

namespace detail {

void out_of_range(const std::string& key, const std::string& allowed, const nlohmann::json& v) {
  throw PipelineError("params." + key, "params." + key + " must be " + allowed + ", got " + v.dump());
}

std::string choices_text(const std::vector<std::string>& choices) {
  if (choices.empty()) return "text";
  std::string out;
  for (const auto& c : choices) out += (out.empty() ? "" : ", ") + c;
  return out;
}

std::string json_cell(const nlohmann::json& v) { return v.is_string() ? v.get<std::string>() : v.dump(); }

}  // namespace detail
}  // namespace psfcam::pipeline
