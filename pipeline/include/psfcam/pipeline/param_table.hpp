#pragma once
// Declarative parameter tables: each mode lists its parameters once (key, the member it sets, the
// allowed range or choices, the unit and a one-line doc), and the parser, the validation, to_json,
// the JSON schema fragment and the README table all come from that one list.
//
// One JSON reader for every value: a number may come as numeric text and a boolean as true/false
// or "true"/"false" (from a shell's `--set k=v`); anything else is a PipelineError naming
// `params.<key>`.

#include <functional>
#include <limits>
#include <nlohmann/json.hpp>
#include <string>
#include <variant>
#include <vector>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {

double read_number(const std::string& field, const nlohmann::json& v);
int read_int(const std::string& field, const nlohmann::json& v);
bool read_bool(const std::string& field, const nlohmann::json& v);
std::string read_string(const std::string& field, const nlohmann::json& v);

// For a mode whose parameters are read key by key rather than through a ParamTable: every key of
// `params` must be one of `known`, else a PipelineError("params.<key>") lists the known ones (a
// misspelt key is an error, never silently ignored).
void check_known_keys(const nlohmann::json& params, const std::string& mode,
                      const std::vector<std::string>& known);

// The values a numeric parameter may take: [min, max] (either end open or absent), optionally
// odd only, optionally with 0 also allowed as "off".
struct Range {
  double min = -std::numeric_limits<double>::infinity();
  double max = std::numeric_limits<double>::infinity();
  bool min_open = false;
  bool max_open = false;
  bool odd = false;
  bool or_off = false;  // 0 is allowed besides the range (the stage is off)

  bool contains(double x) const;
  std::string text() const;  // "≥ 3, odd", "(0, 1]", "0 (off) or ≥ 3, odd"
};

Range at_least(double lo);
Range above(double lo);
Range between(double lo, double hi);  // closed
Range odd_at_least(double lo);
Range any_number();
inline Range or_off(Range r) {
  r.or_off = true;
  return r;
}

template <class P>
using ParamRef = std::variant<int& (*)(P&), double& (*)(P&), bool& (*)(P&), std::string& (*)(P&)>;

template <class P>
struct Param {
  Param(std::string key_, ParamRef<P> ref_, Range range_, std::vector<std::string> choices_,
        std::string unit_, std::string doc_, std::vector<std::string> bool_as_ = std::vector<std::string>())
      : key(std::move(key_)),
        ref(ref_),
        range(range_),
        choices(std::move(choices_)),
        unit(std::move(unit_)),
        doc(std::move(doc_)),
        bool_as(std::move(bool_as_)) {}

  std::string key;
  ParamRef<P> ref;
  Range range;                       // numbers
  std::vector<std::string> choices;  // strings (empty: any text)
  std::string unit;                  // "px", "frames", "" …
  std::string doc;                   // one line
  // A string parameter that also takes a boolean: true → bool_as[0], false → bool_as[1].
  std::vector<std::string> bool_as;
};

// A rule over several parameters, checked after all are read ("dog_sigma_coarse > dog_sigma_fine").
template <class P>
struct CrossRule {
  std::string key;  // the parameter named in the error
  std::function<bool(const P&)> holds;
  std::string text;  // "must exceed dog_sigma_fine"
};

template <class P>
class ParamTable {
 public:
  ParamTable(std::string mode, std::vector<Param<P>> params, std::vector<CrossRule<P>> rules = {})
      : mode_(std::move(mode)), params_(std::move(params)), rules_(std::move(rules)) {}

  const std::vector<Param<P>>& params() const { return params_; }

  // From `params` (an object, or null for the defaults). Unknown keys, wrong types and values
  // out of range are PipelineErrors naming params.<key>.
  P parse(const nlohmann::json& params) const {
    P p{};
    if (params.is_null()) return p;
    if (!params.is_object()) throw PipelineError("params", mode_ + " parameters must be a JSON object");
    for (const auto& [key, v] : params.items()) set(p, find(key), v);
    for (const auto& r : rules_)
      if (!r.holds(p)) throw PipelineError("params." + r.key, "params." + r.key + " " + r.text);
    return p;
  }

  nlohmann::json to_json(const P& p) const {
    nlohmann::json out = nlohmann::json::object();
    P copy = p;
    for (const auto& e : params_)
      out[e.key] = std::visit([&](auto ref) { return nlohmann::json(ref(copy)); }, e.ref);
    return out;
  }

  // {key: {type, default, range|choices, unit, description}} for methods.json and clients.
  nlohmann::json schema() const;
  // The README's table: | key | default | unit | allowed | meaning |
  std::string markdown() const;
  std::string keys() const;  // "d, r, k, …"

 private:
  const Param<P>& find(const std::string& key) const {
    for (const auto& e : params_)
      if (e.key == key) return e;
    throw PipelineError("params." + key,
                        "unknown " + mode_ + " parameter '" + key + "' (known: " + keys() + ")");
  }
  void set(P& p, const Param<P>& e, const nlohmann::json& v) const;
  // The defaults as JSON. GCC 12 at -O3 reports the default object's strings as maybe used
  // uninitialised when it is destroyed (a false positive, in the inlined std::string destructor,
  // that -Werror would make a failure of the Release build); the warning is off here only.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
  nlohmann::json default_json() const {
    const P p{};
    return to_json(p);
  }
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif

  std::string mode_;
  std::vector<Param<P>> params_;
  std::vector<CrossRule<P>> rules_;
};

namespace detail {
[[noreturn]] void out_of_range(const std::string& key, const std::string& allowed, const nlohmann::json& v);
std::string choices_text(const std::vector<std::string>& choices);
std::string json_cell(const nlohmann::json& v);
}  // namespace detail

template <class P>
void ParamTable<P>::set(P& p, const Param<P>& e, const nlohmann::json& v) const {
  const std::string field = "params." + e.key;
  std::visit(
      [&](auto ref) {
        using T = std::remove_reference_t<decltype(ref(p))>;
        if constexpr (std::is_same_v<T, std::string>) {
          std::string s;
          if (!e.bool_as.empty() && (v.is_boolean()))
            s = v.get<bool>() ? e.bool_as[0] : e.bool_as[1];
          else
            s = read_string(field, v);
          bool ok = e.choices.empty();
          for (const auto& c : e.choices) ok = ok || c == s;
          if (!ok) detail::out_of_range(e.key, detail::choices_text(e.choices), v);
          ref(p) = s;
        } else if constexpr (std::is_same_v<T, bool>) {
          ref(p) = read_bool(field, v);
        } else {
          const T x = std::is_same_v<T, int> ? static_cast<T>(read_int(field, v))
                                             : static_cast<T>(read_number(field, v));
          if (!e.range.contains(static_cast<double>(x))) detail::out_of_range(e.key, e.range.text(), v);
          ref(p) = x;
        }
      },
      e.ref);
}

template <class P>
nlohmann::json ParamTable<P>::schema() const {
  const nlohmann::json defaults = default_json();
  nlohmann::json out = nlohmann::json::object();
  for (const auto& e : params_) {
    nlohmann::json s = {{"default", defaults[e.key]}, {"description", e.doc}};
    std::visit(
        [&](auto ref) {
          using T = std::remove_reference_t<decltype(ref(std::declval<P&>()))>;
          if constexpr (std::is_same_v<T, std::string>) {
            s["type"] = "string";
            if (!e.choices.empty()) s["enum"] = e.choices;
          } else if constexpr (std::is_same_v<T, bool>) {
            s["type"] = "boolean";
          } else {
            s["type"] = std::is_same_v<T, int> ? "integer" : "number";
            s["allowed"] = e.range.text();
          }
        },
        e.ref);
    if (!e.unit.empty()) s["unit"] = e.unit;
    out[e.key] = s;
  }
  return out;
}

template <class P>
std::string ParamTable<P>::markdown() const {
  const nlohmann::json defaults = default_json();
  std::string out = "| key | default | unit | allowed | meaning |\n|---|---|---|---|---|\n";
  for (const auto& e : params_) {
    const bool text = std::holds_alternative<std::string& (*)(P&)>(e.ref);
    const bool flag = std::holds_alternative<bool& (*)(P&)>(e.ref);
    const std::string allowed = text   ? detail::choices_text(e.choices)
                                : flag ? "true, false"
                                       : e.range.text();
    out += "| `" + e.key + "` | " + detail::json_cell(defaults[e.key]) + " | " + e.unit + " | " + allowed +
           " | " + e.doc + " |\n";
  }
  return out;
}

template <class P>
std::string ParamTable<P>::keys() const {
  std::string out;
  for (const auto& e : params_) out += (out.empty() ? "" : ", ") + e.key;
  return out;
}

}  // namespace psfcam::pipeline
