#pragma once
// The socket side of psfcamd (Asio): a Unix socket (or one passed by systemd socket activation)
// and optionally TCP. Each connection reads lines through a LineFramer (size limit), hands them to
// the Daemon and writes replies and pushed events in order. Slow readers lose events (counted), never
// replies. The server runs its io_context on two threads; each connection is serialised on a strand.

#include <memory>
#include <string>

#include "psfcam/daemon/daemon.hpp"

namespace psfcam::daemon {

class Server {
 public:
  Server(Daemon& daemon, const config::DaemonConfig& cfg);
  ~Server();
  // Binds (or adopts `listen_fd` >= 0 from socket activation); throws std::runtime_error naming the address.
  void listen(int listen_fd = -1);
  // Runs until stop(); `on_tick` is called about once a second on the io thread (watchdog pings).
  void run(std::function<void()> on_tick = {});
  void stop();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace psfcam::daemon
