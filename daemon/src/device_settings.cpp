#include "psfcam/daemon/device_settings.hpp"

#include <cmath>
#include <sstream>

namespace psfcam::daemon {
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

// The rules of one key: its type and, for numbers, the closed range [lo, hi] (lo excluded when
// `open_lo`); for strings, the allowed values (any when empty) and the longest length.
struct Rule {
  enum class Type { number, integer, string, boolean } type;
  double lo = 0, hi = 0;
  bool open_lo = false;
  std::vector<std::string> values = {};
};

std::string text(double v) {
  std::ostringstream s;
  s << v;
  return s.str();
}

[[noreturn]] void bad(const drivers::Device& d, const std::string& key, const std::string& why) {
  throw CaptureError(Kind::invalid_params, "params.settings" + (key.empty() ? std::string() : "." + key),
                     d.name() + ": settings." + key + ": " + why, {{"device", d.name()}});
}

void check_value(const drivers::Device& d, const std::string& key, const json& v, const Rule& r) {
  using T = Rule::Type;
  if (r.type == T::boolean) {
    if (!v.is_boolean()) bad(d, key, "expected true or false");
    return;
  }
  if (r.type == T::string) {
    if (!v.is_string() || v.get_ref<const std::string&>().size() > 64)
      bad(d, key, "expected a string of at most 64 bytes");
    if (r.values.empty()) return;
    std::string list;
    for (const auto& s : r.values) {
      if (v == s) return;
      list += (list.empty() ? "" : ", ") + s;
    }
    bad(d, key, "expected one of " + list);
  }
  if (!v.is_number()) bad(d, key, r.type == T::integer ? "expected an integer" : "expected a number");
  const double x = v.get<double>();
  if (r.type == T::integer && std::floor(x) != x) bad(d, key, "expected an integer, got " + text(x));
  if (!(r.open_lo ? x > r.lo : x >= r.lo) || !(x <= r.hi))
    bad(d, key,
        text(x) + " is outside " + (r.open_lo ? "(" : "[") + text(r.lo) + ", " + text(r.hi) +
            "] (the device's limits)");
}

// The keys a device of this kind takes, with their rules from the device's own limits.
std::vector<std::pair<std::string, Rule>> rules_for(const drivers::Rig& rig, const drivers::Device& d) {
  using T = Rule::Type;
  std::vector<std::pair<std::string, Rule>> out;
  if (&d == rig.camera.get()) {
    const auto l = rig.camera->limits();
    out = {{"width", {T::integer, 1, static_cast<double>(l.max_width)}},
           {"height", {T::integer, 1, static_cast<double>(l.max_height)}},
           {"bit_depth", {T::integer, 8, 16}},
           {"exposure_us", {T::number, l.min_exposure_us, l.max_exposure_us}},
           {"gain_db", {T::number, 0, l.max_gain_db}},
           {"frame_rate_hz", {T::number, 0, l.max_frame_rate_hz, true}},
           {"trigger", {T::string, 0, 0, false, {"free_run", "software", "external"}}},
           {"trigger_source", {T::string}}};
  } else if (&d == rig.focus.get()) {
    const auto l = rig.focus->limits();
    out = {{"target_mm", {T::number, l.min_mm, l.max_mm}},
           {"speed_mm_s", {T::number, 0, l.max_speed_mm_s, true}}};
  } else if (&d == rig.aperture.get()) {
    out = {{"selected", {T::integer, 0, static_cast<double>(rig.aperture->limits().slots - 1)}}};
  } else if (&d == rig.diffuser.get()) {
    out = {{"inserted", {T::boolean}}};
  }
  // The faults each mock device can play are its own to check (the camera has more than the others).
  if (d.backend() == "mock" && &d != rig.trigger.get() && &d != rig.diffuser.get())
    out.push_back({"inject_fault", {T::string}});
  return out;
}

}  // namespace

void check_device_settings(const drivers::Rig& rig, const drivers::Device& d, const json& settings) {
  if (!settings.is_object()) bad(d, "", "expected an object");
  const auto rules = rules_for(rig, d);
  for (const auto& [key, value] : settings.items()) {
    const Rule* rule = nullptr;
    for (const auto& [name, r] : rules)
      if (name == key) rule = &r;
    if (!rule) {
      std::string known;
      for (const auto& [name, r] : rules) known += (known.empty() ? "" : ", ") + name;
      bad(d, key,
          "unknown setting (" + (known.empty() ? std::string("this device has none") : "known: " + known) +
              ")");
    }
    check_value(d, key, value, *rule);
  }
}

}  // namespace psfcam::daemon
