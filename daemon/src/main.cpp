// psfcamd: the camera rig daemon. See docs/protocol.md for the socket API.
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>

#include <CLI/CLI.hpp>
#include <asio.hpp>
#include <csignal>
#include <cstdlib>
#include <iostream>
#include <thread>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/daemon.hpp"
#include "psfcam/daemon/http_bridge.hpp"
#include "psfcam/daemon/server.hpp"
#include "psfcam/pipeline/allocator.hpp"

#ifdef PSFCAM_HAVE_SYSTEMD
#include <systemd/sd-daemon.h>
#endif

namespace {

void notify(const char* what) {
#ifdef PSFCAM_HAVE_SYSTEMD
  sd_notify(0, what);
#else
  (void)what;
#endif
}

int activated_fd() {
#ifdef PSFCAM_HAVE_SYSTEMD
  const int n = sd_listen_fds(1);
  if (n >= 1) return SD_LISTEN_FDS_START;
#endif
  return -1;
}

bool watchdog_enabled() {
#ifdef PSFCAM_HAVE_SYSTEMD
  uint64_t usec = 0;
  return sd_watchdog_enabled(0, &usec) > 0;
#else
  return false;
#endif
}

}  // namespace

int main(int argc, char** argv) {
  // Sessions, apertures and logs are readable by the psfcam group and nobody else (0640 files,
  // 0750 folders), whatever umask the daemon was started with.
  ::umask(0027);
  psfcam::pipeline::keep_freed_buffers();
  CLI::App app{"psfcamd: PSF-engineered camera rig daemon"};
  std::string config_file = "/etc/psfcamd/psfcamd.json", socket_path, data_dir, tcp, http, log_level;
  app.add_option("--config", config_file, "daemon config file (JSON)")->capture_default_str();
  app.add_option("--socket", socket_path, "Unix socket path (overrides the config)");
  app.add_option("--data-dir", data_dir, "session store folder (overrides the config)");
  app.add_option("--tcp", tcp, "also listen on HOST:PORT (needs tcp.token in the config)");
  app.add_option("--http", http, "serve the browser viewer on HOST:PORT (docs/viewer.md)");
  app.add_option("--log-level", log_level, "trace, debug, info, warn, error, off")
      ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error", "off"}));
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }

  auto logger = spdlog::stderr_color_mt("psfcamd");
  spdlog::set_default_logger(logger);
  spdlog::set_pattern("%Y-%m-%dT%H:%M:%S.%e %^%l%$ %v");

  psfcam::config::DaemonConfig cfg;
  try {
    cfg = psfcam::config::load_daemon_config(config_file);
    if (!socket_path.empty()) cfg.socket = socket_path;
    if (!data_dir.empty()) cfg.data_dir = data_dir;
    if (!tcp.empty()) {
      psfcam::config::parse_host_port(tcp, "--tcp");
      if (cfg.tcp_token.size() < 16)
        throw psfcam::config::ConfigError(config_file, "tcp.token", "--tcp needs a token of at least 16 characters in the config");
      cfg.tcp_enabled = true;
      cfg.tcp_listen = tcp;
    }
    if (!http.empty()) {
      cfg.http_enabled = true;
      cfg.http_listen = http;
      psfcam::config::check_http_listen(cfg, "--http");
    }
    if (!log_level.empty()) cfg.log_level = log_level;
  } catch (const psfcam::config::ConfigError& e) {
    std::cerr << "psfcamd: config error: " << e.what() << "\n";
    return 2;
  }
  spdlog::set_level(spdlog::level::from_str(cfg.log_level));

  // Signals are taken synchronously by a dedicated thread so shutdown runs outside any handler.
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGTERM);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);
  std::signal(SIGPIPE, SIG_IGN);

  try {
    psfcam::daemon::Daemon daemon(cfg);
    daemon.start();
    psfcam::daemon::Server server(daemon, cfg);
    server.listen(activated_fd());
    daemon.set_shutdown_handler([&server] { server.stop(); });
    std::unique_ptr<psfcam::web::HttpServer> viewer;
    if (cfg.http_enabled) {
      viewer = psfcam::daemon::make_http_server(daemon, cfg);
      viewer->start();
      spdlog::info("viewer on {}", viewer->url());
    }

    std::thread signals([&] {
      int sig = 0;
      sigwait(&set, &sig);
      if (sig == SIGTERM || sig == SIGINT || sig == SIGHUP) {
        notify("STOPPING=1");
        daemon.request_shutdown(std::string("signal ") + strsignal(sig));
      }
    });
    signals.detach();

    notify("READY=1");
    spdlog::info("psfcamd ready");
    const bool watchdog = watchdog_enabled();
    server.run([&] {
      if (watchdog) notify("WATCHDOG=1");
    });
    notify("STOPPING=1");
    if (viewer) viewer->stop();
    spdlog::info("stopping: aborting jobs, parking the actuator");
    daemon.stop();
  } catch (const psfcam::config::ConfigError& e) {
    std::cerr << "psfcamd: config error: " << e.what() << "\n";
    return 2;
  } catch (const std::exception& e) {
    std::cerr << "psfcamd: " << e.what() << "\n";
    return 1;
  }
  spdlog::info("psfcamd stopped");
  return 0;
}
