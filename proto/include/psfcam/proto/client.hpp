#pragma once
// A blocking client for psfcamd (used by the psfcam CLI, tests and benchmarks).
// Notifications that arrive while waiting for a reply are queued for next_notification().

#include <chrono>
#include <deque>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>
#include <string>

#include "psfcam/proto/protocol.hpp"

namespace psfcam::proto {

// Could not connect, or the connection broke.
class ConnectionError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

class Client {
 public:
  // "unix:/path", "/path" (Unix socket) or "tcp:HOST:PORT".
  static std::unique_ptr<Client> connect(const std::string& address);
  ~Client();
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  // Sends a request and waits for its reply. Throws RpcError for an error reply,
  // ConnectionError when the connection fails or `timeout` passes.
  nlohmann::json call(const std::string& method, const nlohmann::json& params = nlohmann::json::object(),
                      std::chrono::milliseconds timeout = std::chrono::seconds(60));
  // Sends one raw line (no validation) and returns the raw reply line.
  std::string call_raw(const std::string& line, std::chrono::milliseconds timeout = std::chrono::seconds(60));
  // Next queued or incoming notification ({method, params}), or nullopt after `timeout`.
  std::optional<nlohmann::json> next_notification(std::chrono::milliseconds timeout);

 private:
  explicit Client(int fd);
  std::optional<std::string> read_line(std::chrono::milliseconds timeout);
  void write_all(const std::string& data);

  int fd_ = -1;
  std::string buf_;
  std::deque<nlohmann::json> notifications_;
  std::int64_t next_id_ = 1;
};

}  // namespace psfcam::proto
