#include "psfcam/proto/protocol.hpp"

#include <optional>
#include <set>

#include "psfcam/proto/schema.hpp"

namespace psfcam::proto {

extern const std::string_view kMethodsJson;

std::string_view to_string(ErrorCode code) {
  switch (code) {
    case ErrorCode::parse_error:
      return "parse_error";
    case ErrorCode::invalid_request:
      return "invalid_request";
    case ErrorCode::method_not_found:
      return "method_not_found";
    case ErrorCode::invalid_params:
      return "invalid_params";
    case ErrorCode::internal_error:
      return "internal_error";
    case ErrorCode::busy:
      return "busy";
    case ErrorCode::limit_exceeded:
      return "limit_exceeded";
    case ErrorCode::not_found:
      return "not_found";
    case ErrorCode::device_error:
      return "device_error";
    case ErrorCode::invalid_state:
      return "invalid_state";
    case ErrorCode::unauthorized:
      return "unauthorized";
    case ErrorCode::io_error:
      return "io_error";
    case ErrorCode::pipeline_error:
      return "pipeline_error";
    case ErrorCode::cancelled:
      return "cancelled";
  }
  return "unknown";
}

std::vector<ErrorCode> all_error_codes() {
  return {ErrorCode::parse_error,    ErrorCode::invalid_request, ErrorCode::method_not_found,
          ErrorCode::invalid_params, ErrorCode::internal_error,  ErrorCode::busy,
          ErrorCode::limit_exceeded, ErrorCode::not_found,       ErrorCode::device_error,
          ErrorCode::invalid_state,  ErrorCode::unauthorized,    ErrorCode::io_error,
          ErrorCode::pipeline_error, ErrorCode::cancelled};
}

namespace {

// The first of two passes over a request line: a SAX walk that builds nothing, enforces ParseLimits
// and remembers the top-level id for the error reply. Only a line that passes it is parsed into a
// DOM, by nlohmann-json's plain parser (linear in the line's length). The library's callback
// parser is not used: after every closed object it scans the parent for discarded members, so an
// array of n empty objects costs n^2/2 steps (100 000 of them held a thread for seconds).
class LimitChecker final : public nlohmann::json_sax<nlohmann::json> {
 public:
  struct Break {
    const char* limit;
    std::size_t value;
    const char* what;
  };

  LimitChecker(const ParseLimits& limits, nlohmann::json* id_out) : l_(limits), id_out_(id_out) {}

  const std::optional<Break>& breach() const { return breach_; }

  bool null() override { return scalar(nullptr); }
  bool boolean(bool v) override { return scalar(v); }
  bool number_integer(number_integer_t v) override { return scalar(v); }
  bool number_unsigned(number_unsigned_t v) override { return scalar(v); }
  bool number_float(number_float_t, const string_t&) override {
    want_id_ = false;
    return element();
  }
  bool string(string_t& v) override { return check_string(v) && scalar(v); }
  bool binary(binary_t&) override { return element(); }
  bool start_object(std::size_t) override { return open(false); }
  bool start_array(std::size_t) override { return open(true); }
  bool end_object() override { return close(); }
  bool end_array() override { return close(); }
  bool key(string_t& k) override {
    if (++keys_ > l_.max_keys)
      return fail({"max_keys", l_.max_keys, "the request has more object members than"});
    if (!check_string(k)) return false;
    want_id_ = open_.size() == 1 && k == "id";
    return true;
  }
  bool parse_error(std::size_t, const std::string&, const nlohmann::detail::exception&) override {
    return false;
  }

 private:
  bool fail(Break b) {
    breach_ = b;
    return false;
  }
  // A value inside an array counts towards that array's length.
  bool element() {
    if (open_.empty()) return true;
    auto& [is_array, n] = open_.back();
    if (is_array && ++n > l_.max_array_length)
      return fail(
          {"max_array_length", l_.max_array_length, "an array in the request has more elements than"});
    return true;
  }
  bool scalar(const nlohmann::json& v) {
    if (want_id_ && id_out_) *id_out_ = v;
    want_id_ = false;
    return element();
  }
  bool open(bool is_array) {
    want_id_ = false;
    if (!element()) return false;
    // The request object itself is level 1.
    if (open_.size() + 1 > static_cast<std::size_t>(l_.max_depth))
      return fail({"max_depth", static_cast<std::size_t>(l_.max_depth), "the request nests deeper than"});
    open_.push_back({is_array, 0});
    return true;
  }
  bool close() {
    if (!open_.empty()) open_.pop_back();
    return true;
  }
  bool check_string(const std::string& v) {
    if (v.size() > l_.max_string_bytes)
      return fail(
          {"max_string_bytes", l_.max_string_bytes, "a string in the request is longer (in bytes) than"});
    return true;
  }

  const ParseLimits& l_;
  nlohmann::json* id_out_;
  std::vector<std::pair<bool, std::size_t>> open_;  // per open container: is it an array, elements so far
  std::size_t keys_ = 0;
  bool want_id_ = false;  // the previous event was the request object's "id" key
  std::optional<Break> breach_;
};

}  // namespace

bool constant_time_equal(std::string_view secret, std::string_view candidate) {
  // Every byte of the secret is visited whatever the candidate holds; only the candidate's own
  // length (known to its sender) decides which byte it is compared with.
  volatile unsigned char diff = secret.size() == candidate.size() ? 0 : 1;
  for (std::size_t i = 0; i < secret.size(); ++i) {
    const unsigned char c = i < candidate.size() ? static_cast<unsigned char>(candidate[i]) : 0;
    diff = diff | (static_cast<unsigned char>(secret[i]) ^ c);
  }
  return diff == 0;
}

Request parse_request(std::string_view line, nlohmann::json* id_out, const ParseLimits& limits) {
  LimitChecker checker(limits, id_out);
  const bool well_formed = nlohmann::json::sax_parse(line, &checker);
  if (const auto& b = checker.breach())
    throw RpcError(ErrorCode::limit_exceeded,
                   std::string(b->limit) + ": " + b->what + " " + std::to_string(b->value),
                   {{"limit", b->limit}, {"value", b->value}});
  if (!well_formed) throw RpcError(ErrorCode::parse_error, "the message is not valid JSON");
  nlohmann::json j = nlohmann::json::parse(line, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) throw RpcError(ErrorCode::parse_error, "the message is not valid JSON");
  if (!j.is_object())
    throw RpcError(ErrorCode::invalid_request, "a request must be a JSON object (batches are not supported)");
  Request r;
  if (auto it = j.find("id"); it != j.end()) {
    if (!(it->is_string() || it->is_number_integer() || it->is_number_unsigned() || it->is_null()))
      throw RpcError(ErrorCode::invalid_request, "id: expected a string, an integer or null",
                     {{"field", "id"}});
    r.id = *it;
    if (id_out) *id_out = *it;
  } else {
    r.is_notification = true;
  }
  auto v = j.find("jsonrpc");
  if (v == j.end() || *v != "2.0")
    throw RpcError(ErrorCode::invalid_request, "jsonrpc: expected \"2.0\"", {{"field", "jsonrpc"}});
  auto m = j.find("method");
  if (m == j.end() || !m->is_string())
    throw RpcError(ErrorCode::invalid_request, "method: expected a string", {{"field", "method"}});
  r.method = m->get<std::string>();
  if (auto p = j.find("params"); p != j.end()) {
    if (p->is_null()) {
      r.params = nlohmann::json::object();
    } else if (!p->is_object()) {
      throw RpcError(ErrorCode::invalid_params, "params: expected an object (named parameters)",
                     {{"field", "params"}});
    } else {
      r.params = std::move(*p);
    }
  }
  for (const auto& [k, val] : j.items()) {
    if (k != "jsonrpc" && k != "id" && k != "method" && k != "params")
      throw RpcError(ErrorCode::invalid_request, k + ": unknown member of a request", {{"field", k}});
  }
  return r;
}

const nlohmann::json& method_schema() {
  static const nlohmann::json schema = nlohmann::json::parse(kMethodsJson);
  return schema;
}

bool is_read_only(const std::string& method) {
  static const std::set<std::string> read_only{
      "system.hello",     "system.status", "device.list",     "device.describe",  "device.get",
      "capture.plan",     "job.status",    "job.list",        "events.subscribe", "session.list",
      "session.describe", "session.read",  "pipeline.refocus"};
  return read_only.count(method) > 0;
}

nlohmann::json validate_params(const std::string& method, const nlohmann::json& params) {
  const auto& methods = method_schema()["methods"];
  auto it = methods.find(method);
  if (it == methods.end())
    throw RpcError(ErrorCode::method_not_found,
                   "unknown method '" + method + "' (system.hello lists the methods)", {{"method", method}});
  nlohmann::json schema = (*it)["params"];
  if (schema.contains("$ref")) schema = method_schema()["definitions"][schema["$ref"].get<std::string>()];
  if (auto bad = validate(schema, params, "params")) {
    throw RpcError(ErrorCode::invalid_params, bad->path + ": " + bad->message, {{"field", bad->path}});
  }
  return apply_defaults(schema, params);
}

std::string make_response(const nlohmann::json& id, const nlohmann::json& result) {
  nlohmann::json j{{"jsonrpc", "2.0"}, {"id", id}, {"result", result}};
  return j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) + "\n";
}

std::string make_error(const nlohmann::json& id, ErrorCode code, const std::string& message,
                       const nlohmann::json& data) {
  nlohmann::json err{{"code", static_cast<int>(code)}, {"message", message}};
  nlohmann::json d = data.is_object() ? data : nlohmann::json::object();
  d["name"] = std::string(to_string(code));
  err["data"] = d;
  nlohmann::json j{{"jsonrpc", "2.0"}, {"id", id}, {"error", err}};
  return j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) + "\n";
}

std::string make_notification(const std::string& method, const nlohmann::json& params) {
  nlohmann::json j{{"jsonrpc", "2.0"}, {"method", method}, {"params", params}};
  return j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) + "\n";
}

void LineFramer::feed(std::string_view bytes, std::vector<Item>& out) {
  while (!bytes.empty()) {
    const auto nl = bytes.find('\n');
    const std::string_view chunk = bytes.substr(0, nl);
    if (discarding_) {
      if (nl == std::string_view::npos) return;
      discarding_ = false;
      bytes.remove_prefix(nl + 1);
      continue;
    }
    if (buf_.size() + chunk.size() > max_) {
      buf_.clear();
      out.push_back({"", true});
      if (nl == std::string_view::npos) {
        discarding_ = true;
        return;
      }
      bytes.remove_prefix(nl + 1);
      continue;
    }
    buf_.append(chunk);
    if (nl == std::string_view::npos) return;
    if (!buf_.empty() && buf_.back() == '\r') buf_.pop_back();
    if (!buf_.empty()) out.push_back({std::move(buf_), false});
    buf_.clear();
    bytes.remove_prefix(nl + 1);
  }
}

namespace {
constexpr char kB64[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
}

std::string base64_encode(std::string_view in) {
  std::string out;
  out.reserve((in.size() + 2) / 3 * 4);
  std::size_t i = 0;
  for (; i + 2 < in.size(); i += 3) {
    const unsigned v = (static_cast<unsigned char>(in[i]) << 16) |
                       (static_cast<unsigned char>(in[i + 1]) << 8) | static_cast<unsigned char>(in[i + 2]);
    out += kB64[(v >> 18) & 63];
    out += kB64[(v >> 12) & 63];
    out += kB64[(v >> 6) & 63];
    out += kB64[v & 63];
  }
  if (i < in.size()) {
    unsigned v = static_cast<unsigned char>(in[i]) << 16;
    if (i + 1 < in.size()) v |= static_cast<unsigned char>(in[i + 1]) << 8;
    out += kB64[(v >> 18) & 63];
    out += kB64[(v >> 12) & 63];
    out += i + 1 < in.size() ? kB64[(v >> 6) & 63] : '=';
    out += '=';
  }
  return out;
}

std::string base64_decode(std::string_view in) {
  auto val = [](char c) -> int {
    if (c >= 'A' && c <= 'Z') return c - 'A';
    if (c >= 'a' && c <= 'z') return c - 'a' + 26;
    if (c >= '0' && c <= '9') return c - '0' + 52;
    if (c == '+') return 62;
    if (c == '/') return 63;
    return -1;
  };
  if (in.size() % 4 != 0) throw std::invalid_argument("base64: length is not a multiple of 4");
  std::string out;
  out.reserve(in.size() / 4 * 3);
  for (std::size_t i = 0; i < in.size(); i += 4) {
    int v[4];
    int pad = 0;
    for (int k = 0; k < 4; ++k) {
      const char c = in[i + static_cast<std::size_t>(k)];
      if (c == '=' && i + 4 == in.size() && k >= 2) {
        v[k] = 0;
        ++pad;
      } else {
        v[k] = val(c);
        if (v[k] < 0 || pad) throw std::invalid_argument("base64: invalid character");
      }
    }
    const unsigned x = (static_cast<unsigned>(v[0]) << 18) | (static_cast<unsigned>(v[1]) << 12) |
                       (static_cast<unsigned>(v[2]) << 6) | static_cast<unsigned>(v[3]);
    out += static_cast<char>((x >> 16) & 255);
    if (pad < 2) out += static_cast<char>((x >> 8) & 255);
    if (pad < 1) out += static_cast<char>(x & 255);
  }
  return out;
}

}  // namespace psfcam::proto
