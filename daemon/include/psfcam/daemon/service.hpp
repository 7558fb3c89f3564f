#pragma once
// psfcamd as a systemd service: sd_notify messages (READY, STATUS, STOPPING, WATCHDOG), the
// listening socket systemd passes (socket activation), and a watchdog that pings only while the
// daemon is healthy. Without libsystemd every call is a no-op and no socket is passed.

#include <atomic>
#include <condition_variable>
#include <functional>
#include <mutex>
#include <string>
#include <thread>

namespace psfcam::daemon::service {

// Sends one sd_notify message ("READY=1", "STATUS=...") to $NOTIFY_SOCKET when it is set.
void notify(const std::string& what);

// The first socket passed by systemd (LISTEN_FDS/LISTEN_PID), or -1.
int listen_fd();

// Pings WATCHDOG=1 every half of $WATCHDOG_USEC (when systemd set it for this process) while
// `stalled(max_age_s)` returns ""; when it returns a reason instead, the pings stop (systemd then
// restarts the service after WatchdogSec) and the reason goes out once as STATUS.
class Watchdog {
 public:
  using StallCheck = std::function<std::string(double max_age_s)>;
  explicit Watchdog(StallCheck stalled);
  ~Watchdog();
  Watchdog(const Watchdog&) = delete;
  Watchdog& operator=(const Watchdog&) = delete;

  bool enabled() const { return interval_us_ > 0; }
  // How old a heartbeat may be before the daemon counts as stalled: the ping interval, at least 3 s.
  double max_age_s() const;

 private:
  void loop();

  StallCheck stalled_;
  std::uint64_t interval_us_ = 0;
  std::mutex m_;
  std::condition_variable cv_;
  bool stop_ = false;
  std::thread thread_;
};

}  // namespace psfcam::daemon::service
