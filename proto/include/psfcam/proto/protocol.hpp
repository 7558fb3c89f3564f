#pragma once
// The psfcamd wire protocol: JSON-RPC 2.0, one JSON object per line (docs/protocol.md).
// Framing, request parsing and validation against the method schema (proto/schema/methods.json),
// stable error codes, and builders for responses and notifications.

#include <cstddef>
#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

namespace psfcam::proto {

inline constexpr const char* kProtocolVersion = "1.0";
inline constexpr std::size_t kDefaultMaxMessageBytes = 1 << 20;

// Stable error codes. -327xx are JSON-RPC's own; -320xx are psfcamd's.
enum class ErrorCode : int {
  parse_error = -32700,      // not JSON
  invalid_request = -32600,  // JSON but not a JSON-RPC 2.0 request (or too large)
  method_not_found = -32601,
  invalid_params = -32602,  // data.field names the parameter
  internal_error = -32603,
  busy = -32000,            // a capture is already running or queued
  limit_exceeded = -32001,  // data.limit names the limit (max_message_bytes, max_clients, ...)
  not_found = -32002,       // session, job, device or file; data.field says which
  device_error = -32003,    // data.device, data.kind (lost, timeout, ...)
  invalid_state = -32004,   // not allowed in the current state; data.state
  unauthorized = -32005,    // TCP without a valid token
  io_error = -32006,        // disk full, unreadable file; data.path
  pipeline_error = -32007,  // a pipeline stage rejected its input; data.field
  cancelled = -32008,
};

std::string_view to_string(ErrorCode code);
std::vector<ErrorCode> all_error_codes();

// An error to send back: code, a message a person can act on, and data naming the field.
class RpcError : public std::runtime_error {
 public:
  RpcError(ErrorCode code, const std::string& message, nlohmann::json data = nlohmann::json::object())
      : std::runtime_error(message), code_(code), data_(std::move(data)) {}
  ErrorCode code() const { return code_; }
  const nlohmann::json& data() const { return data_; }

 private:
  ErrorCode code_;
  nlohmann::json data_;
};

// Limits enforced while a request line is parsed, before any value is built past them, so a hostile
// line (deep nesting, huge arrays, many keys, long strings) costs at most one bounded parse.
struct ParseLimits {
  int max_depth = 64;                     // nested arrays/objects, the request object itself is depth 1
  std::size_t max_keys = 10000;           // object members in the whole request
  std::size_t max_array_length = 100000;  // elements of any one array
  std::size_t max_string_bytes = 65536;   // any one string or key
};

struct Request {
  nlohmann::json id;  // null for notifications (no reply expected)
  std::string method;
  nlohmann::json params = nlohmann::json::object();
  bool is_notification = false;
};

// Parses one line. Throws RpcError(parse_error | invalid_request | limit_exceeded); a broken parse
// limit is limit_exceeded with data.limit naming it (max_depth, max_keys, max_array_length,
// max_string_bytes) and data.value its number. On invalid_request and limit_exceeded, `id_out` gets
// the request id when one could be read, so the error reply can carry it. params are moved, never
// copied, out of the parsed line.
Request parse_request(std::string_view line, nlohmann::json* id_out = nullptr,
                      const ParseLimits& limits = {});

// Compares a secret with a candidate in time that depends only on the secret's length.
bool constant_time_equal(std::string_view secret, std::string_view candidate);

// The method table (embedded copy of proto/schema/methods.json).
const nlohmann::json& method_schema();
// Validates params against the method's schema: RpcError(method_not_found | invalid_params).
// Returns params with schema defaults applied.
nlohmann::json validate_params(const std::string& method, const nlohmann::json& params);
// True for a method that only reads (status, lists, descriptions, plans, session files, refocus):
// what a read-only client (the viewer's WebSocket without the token) may call.
bool is_read_only(const std::string& method);

std::string make_response(const nlohmann::json& id, const nlohmann::json& result);
std::string make_error(const nlohmann::json& id, ErrorCode code, const std::string& message,
                       const nlohmann::json& data = nlohmann::json::object());
std::string make_notification(const std::string& method, const nlohmann::json& params);

// Splits a byte stream into lines and enforces the size limit. A line longer than the limit is
// discarded up to its newline and reported once as oversized, so the connection keeps working.
class LineFramer {
 public:
  explicit LineFramer(std::size_t max_bytes = kDefaultMaxMessageBytes) : max_(max_bytes) {}
  struct Item {
    std::string line;
    bool oversized = false;  // line is empty; the peer sent more than max_bytes without a newline
  };
  // Feed bytes; complete lines (without '\n', '\r' stripped) are appended to `out`.
  void feed(std::string_view bytes, std::vector<Item>& out);
  std::size_t buffered() const { return buf_.size(); }
  // True while a line has begun and its newline has not arrived (also while discarding one).
  bool mid_line() const { return !buf_.empty() || discarding_; }
  std::size_t max_bytes() const { return max_; }
  void set_max_bytes(std::size_t max_bytes) { max_ = max_bytes; }

 private:
  std::size_t max_;
  std::string buf_;
  bool discarding_ = false;
};

// Base64 (RFC 4648) for session.read chunks.
std::string base64_encode(std::string_view bytes);
std::string base64_decode(std::string_view text);  // throws std::invalid_argument

}  // namespace psfcam::proto
