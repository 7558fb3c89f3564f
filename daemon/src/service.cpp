#include "psfcam/daemon/service.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>

#ifdef PSFCAM_HAVE_SYSTEMD
#include <systemd/sd-daemon.h>
#endif

namespace psfcam::daemon::service {

void notify(const std::string& what) {
#ifdef PSFCAM_HAVE_SYSTEMD
  sd_notify(0, what.c_str());
#else
  (void)what;
#endif
}

int listen_fd() {
#ifdef PSFCAM_HAVE_SYSTEMD
  if (sd_listen_fds(1) >= 1) return SD_LISTEN_FDS_START;
#endif
  return -1;
}

Watchdog::Watchdog(StallCheck stalled) : stalled_(std::move(stalled)) {
#ifdef PSFCAM_HAVE_SYSTEMD
  std::uint64_t usec = 0;
  if (sd_watchdog_enabled(0, &usec) > 0 && usec > 0) interval_us_ = std::max<std::uint64_t>(usec / 2, 1);
#endif
  if (enabled()) {
    spdlog::info("watchdog: pinging every {:.3f} s while healthy", static_cast<double>(interval_us_) * 1e-6);
    thread_ = std::thread([this] { loop(); });
  }
}

Watchdog::~Watchdog() {
  {
    std::lock_guard lk(m_);
    stop_ = true;
  }
  cv_.notify_all();
  if (thread_.joinable()) thread_.join();
}

double Watchdog::max_age_s() const { return std::max(3.0, static_cast<double>(interval_us_) * 1e-6); }

void Watchdog::loop() {
  std::string withheld;
  std::unique_lock lk(m_);
  while (!cv_.wait_for(lk, std::chrono::microseconds(interval_us_), [this] { return stop_; })) {
    const std::string why = stalled_(max_age_s());
    if (why.empty()) {
      if (!withheld.empty()) spdlog::info("watchdog: healthy again, pinging");
      withheld.clear();
      notify("WATCHDOG=1");
    } else if (why != withheld) {
      withheld = why;
      spdlog::error("watchdog: not pinging: {}", why);
      notify("STATUS=watchdog withheld: " + why);
    }
  }
}

}  // namespace psfcam::daemon::service
