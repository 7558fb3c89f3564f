// psfcamd: the camera rig daemon. See docs/protocol.md for the socket API.
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>

#include <CLI/CLI.hpp>
#include <asio.hpp>
#include <atomic>
#include <chrono>
#include <csignal>
#include <cstdlib>
#include <iostream>
#include <opencv2/core/utility.hpp>
#include <thread>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/daemon.hpp"
#include "psfcam/daemon/http_bridge.hpp"
#include "psfcam/daemon/server.hpp"
#include "psfcam/daemon/service.hpp"
#include "psfcam/pipeline/allocator.hpp"

namespace {

using psfcam::daemon::service::notify;

std::int64_t steady_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// "" while the event loop ticks and the device monitor keeps its rounds, otherwise why not.
std::string stall_reason(const std::atomic<std::int64_t>& loop_beat_ns, const psfcam::daemon::Daemon& daemon,
                         double max_age_s) {
  const std::string limit = " for more than " + std::to_string(static_cast<int>(max_age_s)) + " s";
  if (static_cast<double>(steady_ns() - loop_beat_ns.load()) * 1e-9 > max_age_s)
    return "the event loop has not ticked" + limit;
  if (daemon.monitor_age_s() > max_age_s)
    return "the device monitor has not finished a round" + limit + " (a hung device)";
  return "";
}

// The STATUS= line systemctl status shows: the daemon's state and why it is in it.
std::string state_line(psfcam::daemon::Daemon& daemon) {
  const std::string reason = daemon.state().reason();
  return std::string(to_string(daemon.state().state())) + (reason.empty() ? "" : ": " + reason);
}

// Signals are taken synchronously by a dedicated thread so shutdown runs outside any handler.
void take_signals(sigset_t set, psfcam::daemon::Daemon& daemon) {
  std::thread([set, &daemon] {
    int sig = 0;
    sigwait(&set, &sig);
    if (sig == SIGTERM || sig == SIGINT || sig == SIGHUP) {
      notify("STOPPING=1");
      notify(std::string("STATUS=stopping: signal ") + strsignal(sig));
      daemon.request_shutdown(std::string("signal ") + strsignal(sig));
    }
  }).detach();
}

// The command line: each option given overrides the config file's entry.
struct Options {
  std::string config_file = "/etc/psfcamd/psfcamd.json", socket_path, data_dir, tcp, http, log_level;
};

// psfcamd's options, each bound to its field of `o`.
void add_options(CLI::App& app, Options& o) {
  app.add_option("--config", o.config_file, "daemon config file (JSON)")->capture_default_str();
  app.add_option("--socket", o.socket_path, "Unix socket path (overrides the config)");
  app.add_option("--data-dir", o.data_dir, "session store folder (overrides the config)");
  app.add_option("--tcp", o.tcp, "also listen on HOST:PORT (needs tcp.token in the config)");
  app.add_option("--http", o.http, "serve the browser viewer on HOST:PORT (docs/viewer.md)");
  app.add_option("--log-level", o.log_level, "trace, debug, info, warn, error, off")
      ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error", "off"}));
}

// The config file with the command line's overrides; ConfigError when either is wrong.
psfcam::config::DaemonConfig load_config(const Options& o) {
  psfcam::config::DaemonConfig cfg = psfcam::config::load_daemon_config(o.config_file);
  if (!o.socket_path.empty()) cfg.socket = o.socket_path;
  if (!o.data_dir.empty()) cfg.data_dir = o.data_dir;
  if (!o.tcp.empty()) {
    psfcam::config::parse_host_port(o.tcp, "--tcp");
    if (cfg.tcp_token.size() < 16)
      throw psfcam::config::ConfigError(o.config_file, "tcp.token",
                                        "--tcp needs a token of at least 16 characters in the config");
    cfg.tcp_enabled = true;
    cfg.tcp_listen = o.tcp;
  }
  if (!o.http.empty()) {
    cfg.http_enabled = true;
    cfg.http_listen = o.http;
    psfcam::config::check_http_listen(cfg, "--http");
  }
  if (!o.log_level.empty()) cfg.log_level = o.log_level;
  return cfg;
}

// SIGTERM, SIGINT and SIGHUP blocked in every thread (take_signals waits for them); SIGPIPE ignored.
sigset_t block_signals() {
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGTERM);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);
  std::signal(SIGPIPE, SIG_IGN);
  return set;
}

// The daemon, its socket server and the viewer (when configured), until a shutdown is requested.
void serve(const psfcam::config::DaemonConfig& cfg, sigset_t set) {
  psfcam::daemon::Daemon daemon(cfg);
  daemon.start();
  psfcam::pipeline::release_freed_buffers();  // the rig's start-up temporaries (the simulator's scene)
  psfcam::daemon::Server server(daemon, cfg);
  server.listen(psfcam::daemon::service::listen_fd());
  daemon.set_shutdown_handler([&server] { server.stop(); });
  std::unique_ptr<psfcam::web::HttpServer> viewer;
  if (cfg.http_enabled) {
    viewer = psfcam::daemon::make_http_server(daemon, cfg);
    viewer->start();
    spdlog::info("viewer on {}", viewer->url());
  }

  take_signals(set, daemon);

  std::atomic<std::int64_t> loop_beat_ns{steady_ns()};
  psfcam::daemon::service::Watchdog watchdog(
      [&](double max_age_s) { return stall_reason(loop_beat_ns, daemon, max_age_s); });
  std::string status = state_line(daemon);
  notify("READY=1\nSTATUS=" + status);
  spdlog::info("psfcamd ready");
  server.run([&] {
    loop_beat_ns = steady_ns();
    const std::string now = state_line(daemon);
    if (now != status) notify("STATUS=" + (status = now));
  });
  notify("STOPPING=1");
  if (viewer) viewer->stop();
  spdlog::info("stopping: aborting jobs, parking the actuator");
  daemon.stop();
}

}  // namespace

int main(int argc, char** argv) {
  // Sessions, apertures and logs are readable by the psfcam group and nobody else (0640 files,
  // 0750 folders), whatever umask the daemon was started with.
  ::umask(0027);
  psfcam::pipeline::keep_freed_buffers();
  psfcam::pipeline::use_one_heap_arena();
  CLI::App app{"psfcamd: PSF-engineered camera rig daemon"};
  Options options;
  add_options(app, options);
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
    cfg = load_config(options);
  } catch (const psfcam::config::ConfigError& e) {
    std::cerr << "psfcamd: config error: " << e.what() << "\n";
    return 2;
  }
  spdlog::set_level(spdlog::level::from_str(cfg.log_level));
#if defined(__SANITIZE_THREAD__)
  // OpenCV's parallel loops run on its TBB pool, which synchronises in code ThreadSanitizer does
  // not see (every loop would be reported). Under TSan they run on the calling thread: the
  // daemon's own threads are what the tsan build checks.
  cv::setNumThreads(0);
  spdlog::info("ThreadSanitizer build: OpenCV's parallel loops run sequentially");
#endif

  const sigset_t set = block_signals();
  try {
    serve(cfg, set);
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
