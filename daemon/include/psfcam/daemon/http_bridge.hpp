#pragma once
// psfcamd's browser viewer (docs/viewer.md): the web part's HTTP server over the data dir's
// sessions, its WebSocket wired to Daemon::handle, so a WebSocket request takes the socket's path
// (schema validation, limits, authorisation, events) and nothing is answered twice.

#include <memory>

#include "psfcam/daemon/daemon.hpp"
#include "psfcam/web/http_server.hpp"

namespace psfcam::daemon {

// The server for cfg.http_listen, not started. With tcp.token set, every WebSocket starts
// read-only (psfcam::proto::is_read_only) until system.hello carries the token; without one (only
// allowed on the loopback) it has the Unix socket's rights.
std::unique_ptr<web::HttpServer> make_http_server(Daemon& daemon, const config::DaemonConfig& cfg);

}  // namespace psfcam::daemon
