#include "psfcam/daemon/http_bridge.hpp"

#include <spdlog/spdlog.h>

#include <atomic>

#include "psfcam/web/chart_view.hpp"

namespace psfcam::daemon {
namespace {

// Connection ids of WebSockets, apart from the socket server's (which count up from 1): the event
// bus keys subscriptions by connection id.
std::atomic<std::uint64_t> next_ws_id{std::uint64_t{1} << 48};

class DaemonPeer : public web::RpcPeer {
 public:
  DaemonPeer(Daemon& daemon, bool token_required, std::function<void(const std::string&)> push)
      : daemon_(daemon) {
    info_.id = next_ws_id++;
    info_.tcp = token_required;  // system.hello then checks the token
    info_.authenticated = true;  // reading needs no hello
    info_.read_only = token_required;
    info_.name = "websocket";
    info_.sink = std::move(push);
  }
  ~DaemonPeer() override { daemon_.client_disconnected(info_); }
  std::string handle(const std::string& message) override { return daemon_.handle(message, info_); }

 private:
  Daemon& daemon_;
  ClientInfo info_;
};

}  // namespace

std::unique_ptr<web::HttpServer> make_http_server(Daemon& daemon, const config::DaemonConfig& cfg) {
  web::HttpOptions opt;
  opt.listen = cfg.http_listen;
  opt.sessions_root = cfg.data_dir / "sessions";
  opt.charts_dir = cfg.http_charts_dir.empty() ? web::default_charts_dir() : cfg.http_charts_dir;
  if (cfg.http_enabled) {
    if (opt.charts_dir.empty())
      spdlog::warn("viewer: no reference charts found (set http.charts_dir)");
    else
      spdlog::debug("viewer: reference charts from {}", opt.charts_dir.string());
  }
  opt.max_message_bytes = cfg.limits.max_message_bytes;
  opt.max_connections = cfg.limits.max_clients;
  const bool token_required = !cfg.tcp_token.empty();
  opt.info = {{"server", "psfcamd"}, {"token_required", token_required}, {"rig", cfg.rig.value("name", "")}};
  opt.rpc = [&daemon,
             token_required](std::function<void(const std::string&)> push) -> std::unique_ptr<web::RpcPeer> {
    return std::make_unique<DaemonPeer>(daemon, token_required, std::move(push));
  };
  return std::make_unique<web::HttpServer>(std::move(opt));
}

}  // namespace psfcam::daemon
