// Structure-aware fuzzing of the request path: the input bytes steer a generator (FuzzedDataProvider)
// that writes request lines a byte-level fuzzer rarely reaches — nesting hundreds of thousands deep,
// long arrays, many keys, long strings, huge numbers — and requests for every method of
// proto/schema/methods.json with its parameters mutated around their schema (wrong types, values
// past minimum/maximum, strings past maxLength, arrays past maxItems, unknown keys).
//
// Every line goes through what psfcamd does before dispatch: LineFramer (1 MiB), parse_request
// with the default ParseLimits, validate_params, and an error or response reply. Nothing may crash;
// every line either parses or yields an RpcError, and what parses respects the limits.
//
// Input layout (FuzzedDataProvider takes integers from the end): the last byte picks the shape
// (0 schema-guided, 1 deep nesting, 2 long array, 3 many keys, 4 long string, 5 huge number); the
// seeds in tests/fuzz/seeds/structured start each shape.
#include <fuzzer/FuzzedDataProvider.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <string>
#include <vector>

#include "psfcam/proto/protocol.hpp"

namespace {

using nlohmann::json;
using psfcam::proto::ParseLimits;

constexpr std::size_t kMaxLine = psfcam::proto::kDefaultMaxMessageBytes;

std::string envelope(const std::string& method, const std::string& params) {
  return R"({"jsonrpc":"2.0","id":1,"method":)" + json(method).dump() + R"(,"params":)" + params + "}";
}

// A number that is hard on a parser: long digit runs, exponents past double's range, edges.
std::string huge_number(FuzzedDataProvider& in) {
  switch (in.ConsumeIntegralInRange(0, 5)) {
    case 0:
      return std::string(in.ConsumeIntegralInRange<std::size_t>(1, 400000), '9');
    case 1:
      return "1e" + std::to_string(in.ConsumeIntegral<int>());
    case 2:
      return "-0." + std::string(in.ConsumeIntegralInRange<std::size_t>(1, 100000), '0') + "1";
    case 3:
      return "18446744073709551616";
    case 4:
      return "-9223372036854775809";
    default:
      return std::to_string(in.ConsumeFloatingPoint<double>());
  }
}

// Nesting written as text in a loop, so the generator itself never recurses deeply.
std::string deep(FuzzedDataProvider& in) {
  const std::size_t depth = in.ConsumeIntegralInRange<std::size_t>(1, 600000);
  const bool objects = in.ConsumeBool();
  std::string s;
  s.reserve(depth * (objects ? 6 : 2));
  for (std::size_t i = 0; i < depth; ++i) s += objects ? "{\"a\":" : "[";
  s += in.ConsumeBool() ? "0" : "";
  if (objects && s.back() != '0') s += "0";
  for (std::size_t i = 0; i < depth; ++i) s += objects ? "}" : "]";
  return s;
}

std::string long_array(FuzzedDataProvider& in) {
  const std::size_t n = in.ConsumeIntegralInRange<std::size_t>(0, 500000);
  const char* item = in.PickValueInArray({"0", "[]", "{}", "\"\"", "null", "1.5"});
  std::string s = "[";
  for (std::size_t i = 0; i < n; ++i) (s += i ? "," : "") += item;
  return s + "]";
}

std::string many_keys(FuzzedDataProvider& in) {
  const std::size_t n = in.ConsumeIntegralInRange<std::size_t>(0, 100000);
  const bool duplicate = in.ConsumeBool();
  std::string s = "{";
  for (std::size_t i = 0; i < n; ++i)
    s += (i ? ",\"k" : "\"k") + (duplicate ? std::string() : std::to_string(i)) + "\":0";
  return s + "}";
}

std::string long_string(FuzzedDataProvider& in) {
  const std::size_t n = in.ConsumeIntegralInRange<std::size_t>(0, 900000);
  const char* piece = in.PickValueInArray({"a", "\\u0000", "\\ud800", "\\\"", "\xc3\xa9", "\xff"});
  std::string s = "\"";
  while (s.size() < n) s += piece;
  return s + "\"";
}

// A value for one property of a method's schema, kept valid or pushed just past its constraints.
json mutate(FuzzedDataProvider& in, const json& prop, int level);

json value_of_type(FuzzedDataProvider& in, const std::string& type, const json& prop, int level) {
  if (type == "integer" || type == "number") {
    const double lo = prop.value("minimum", -1e6), hi = prop.value("maximum", 1e6);
    switch (in.ConsumeIntegralInRange(0, 3)) {
      case 0:
        return lo - 1;
      case 1:
        return hi + 1;
      case 2:
        return type == "integer" ? json(in.ConsumeIntegral<std::int64_t>())
                                 : json(in.ConsumeFloatingPoint<double>());
      default:
        return lo + (hi - lo) * in.ConsumeProbability<double>();
    }
  }
  if (type == "string") {
    const std::size_t max = prop.value("maxLength", 64);
    return std::string(in.ConsumeIntegralInRange<std::size_t>(0, max + 2),
                       in.ConsumeIntegralInRange<char>('.', 'z'));
  }
  if (type == "boolean") return in.ConsumeBool();
  if (type == "array") {
    json a = json::array();
    const std::size_t n = in.ConsumeIntegralInRange<std::size_t>(0, prop.value("maxItems", 8) + 2);
    for (std::size_t i = 0; i < n && in.remaining_bytes(); ++i)
      a.push_back(mutate(in, prop.value("items", json::object()), level + 1));
    return a;
  }
  if (type == "object") {
    json o = json::object();
    // Bound to a name: items() of a temporary would dangle inside the loop.
    const json props = prop.value("properties", json::object());
    for (const auto& [k, p] : props.items())
      if (in.ConsumeBool()) o[k] = mutate(in, p, level + 1);
    return o;
  }
  return nullptr;
}

json mutate(FuzzedDataProvider& in, const json& prop, int level) {
  if (level > 6 || !in.remaining_bytes()) return nullptr;
  if (prop.contains("enum") && in.ConsumeBool()) {
    const auto& e = prop["enum"];
    return e[in.ConsumeIntegralInRange<std::size_t>(0, e.size() - 1)];
  }
  std::string type = "object";
  if (prop.contains("type")) {
    const auto& t = prop["type"];
    type = t.is_array() ? t[in.ConsumeIntegralInRange<std::size_t>(0, t.size() - 1)].get<std::string>()
                        : t.get<std::string>();
  }
  // Sometimes the wrong type altogether.
  if (in.ConsumeIntegralInRange(0, 7) == 0)
    type = in.PickValueInArray({"integer", "number", "string", "boolean", "array", "object", "null"});
  return value_of_type(in, type, prop, level);
}

std::string schema_guided(FuzzedDataProvider& in) {
  const auto& schema = psfcam::proto::method_schema();
  const auto& methods = schema["methods"];
  auto it = methods.begin();
  std::advance(it, in.ConsumeIntegralInRange<std::size_t>(0, methods.size() - 1));
  json p = it.value().value("params", json::object());
  if (p.contains("$ref")) p = schema["definitions"][p["$ref"].get<std::string>()];
  json params = value_of_type(in, "object", p, 0);
  if (in.ConsumeIntegralInRange(0, 7) == 0)
    params["unknown_" + std::to_string(in.ConsumeIntegral<std::uint8_t>())] = 1;
  std::string text = params.dump();
  // Splice a hostile value in place of the closing brace now and then.
  if (in.ConsumeIntegralInRange(0, 3) == 0 && text.size() > 1) {
    text.pop_back();
    text += std::string(text.size() > 1 ? "," : "") +
            "\"x\":" + (in.ConsumeBool() ? deep(in) : huge_number(in)) + "}";
  }
  return envelope(it.key(), text);
}

std::string generate(FuzzedDataProvider& in) {
  switch (in.ConsumeIntegralInRange(0, 5)) {
    case 1:
      return envelope("system.status", "{\"a\":" + deep(in) + "}");
    case 2:
      return envelope("aperture.upload", "{\"slot\":0,\"pattern\":" + long_array(in) + "}");
    case 3:
      return envelope("system.hello", many_keys(in));
    case 4:
      return envelope("system.hello", "{\"client\":" + long_string(in) + "}");
    case 5:
      return envelope("capture.plan",
                      "{\"mode\":\"sweep\",\"params\":{\"z_min_m\":" + huge_number(in) + "}}");
    default:
      return schema_guided(in);
  }
}

// Depth of a parsed value, walked with an explicit stack.
int depth_of(const json& root) {
  int deepest = 0;
  std::vector<std::pair<const json*, int>> stack{{&root, 1}};
  while (!stack.empty()) {
    auto [v, d] = stack.back();
    stack.pop_back();
    if (!v->is_structured()) continue;
    deepest = std::max(deepest, d);
    for (const auto& child : *v) stack.push_back({&child, d + 1});
  }
  return deepest;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace psfcam::proto;
  FuzzedDataProvider in(data, size);
  std::string line = generate(in);
  line += '\n';
  LineFramer framer(kMaxLine);
  std::vector<LineFramer::Item> items;
  framer.feed(line, items);
  const ParseLimits limits;
  for (const auto& item : items) {
    if (item.oversized) continue;
    json id;
    try {
      Request r = parse_request(item.line, &id, limits);
      // The request object is level 1, its params level 2.
      if (depth_of(r.params) + 1 > limits.max_depth) std::abort();
      (void)make_response(r.id, validate_params(r.method, r.params));
    } catch (const RpcError& e) {
      if (e.code() == ErrorCode::limit_exceeded && !e.data().contains("limit")) std::abort();
      (void)make_error(id, e.code(), e.what(), e.data());
    }
  }
  return 0;
}
