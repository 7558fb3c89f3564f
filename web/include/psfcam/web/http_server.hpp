#pragma once
// The viewer's HTTP server (Boost.Beast on its own Boost.Asio io_context, two threads, a strand per
// connection): the embedded static files, the read-only REST view of sessions (SessionView),
// the reference charts (ChartView), /api/info, and a WebSocket at /ws whose text messages are JSON-RPC
// requests handed to an RpcPeer (psfcamd: Daemon::handle), with the peer's notifications pushed back.
// Requests other than GET are refused, CORS is closed (no Access-Control-* header, a cross-origin WebSocket
// upgrade is refused), and on a loopback bind the Host header must name the loopback (no DNS rebinding).

#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

namespace psfcam::web {

// One WebSocket's JSON-RPC endpoint. handle() gets one message and returns the reply ("" for a
// notification); it may be called from any io thread, one call at a time per peer.
class RpcPeer {
 public:
  virtual ~RpcPeer() = default;
  virtual std::string handle(const std::string& message) = 0;
};
// Opens a peer for a new WebSocket; `push` sends a notification to it (thread-safe, never blocks).
using RpcOpener = std::function<std::unique_ptr<RpcPeer>(std::function<void(const std::string&)> push)>;

struct HttpOptions {
  std::string listen = "127.0.0.1:8080";    // HOST:PORT, an IP address; port 0 picks a free one
  std::filesystem::path sessions_root;      // folder of session folders
  std::string only_session;                 // when set, the one session served (psfcam view)
  std::filesystem::path charts_dir;         // the reference charts (ChartView); empty: none
  std::size_t max_message_bytes = 1 << 20;  // a WebSocket message (the socket's limit)
  std::size_t max_header_bytes = 8192;      // a request's header block (method, target, fields)
  int max_connections = 64;
  RpcOpener rpc;                                   // empty: no /ws (a folder viewer)
  nlohmann::json info = nlohmann::json::object();  // merged into /api/info (e.g. token_required)
};

class HttpServer {
 public:
  explicit HttpServer(HttpOptions options);
  ~HttpServer();
  // Binds and starts serving on two threads; throws std::runtime_error naming the address.
  void start();
  void stop();
  unsigned short port() const;
  // http://HOST:PORT/ as a browser on this machine reaches it.
  std::string url() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// True for 127.0.0.0/8 and ::1 (throws std::runtime_error when `host` is not an IP address).
bool is_loopback_address(const std::string& host);

}  // namespace psfcam::web
