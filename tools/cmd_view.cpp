// `psfcam view SESSION [--listen HOST:PORT] [--no-open] [--for SECONDS] [--charts DIR]`: serves one
// session folder to the browser viewer (the same embedded page, REST view and reference charts as
// psfcamd, without the WebSocket: no live view, no controls) on the loopback, prints the URL and
// opens it when a display is there.
#include <signal.h>

#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <memory>
#include <opencv2/core/utility.hpp>

#include "commands.hpp"
#include "psfcam/web/chart_view.hpp"
#include "psfcam/web/http_server.hpp"

namespace psfcam::tools {
namespace {
namespace fs = std::filesystem;

struct ViewArgs {
  std::string session;
  std::string listen = "127.0.0.1:0";
  bool no_open = false;
  double for_s = 0;    // 0: until SIGINT / SIGTERM
  std::string charts;  // the reference charts' folder; empty: web::default_charts_dir()
};

void open_in_browser(const std::string& url) {
  if (!std::getenv("DISPLAY") && !std::getenv("WAYLAND_DISPLAY")) return;
  if (std::system("command -v xdg-open >/dev/null 2>&1") != 0) return;
  const std::string cmd = "xdg-open '" + url + "' >/dev/null 2>&1 &";
  if (std::system(cmd.c_str()) != 0)
    std::cerr << "psfcam view: could not open a browser; open the URL above\n";
}

// Blocks until SIGINT/SIGTERM, or `seconds` have passed when > 0.
void wait_for_signal(const sigset_t& set, double seconds) {
  if (seconds > 0) {
    timespec ts{static_cast<time_t>(seconds),
                static_cast<long>((seconds - static_cast<time_t>(seconds)) * 1e9)};
    sigtimedwait(&set, nullptr, &ts);
  } else {
    int sig = 0;
    sigwait(&set, &sig);
  }
}

void run(const ViewArgs& a, const GlobalOptions& opts, int& exit_code) {
  std::error_code ec;
  const fs::path dir = fs::weakly_canonical(fs::path(a.session), ec);
  if (ec || !fs::is_regular_file(dir / "meta.json")) {
    std::cerr << "psfcam view: SESSION: " << a.session << " is not a session folder (no meta.json)\n";
    exit_code = kExitUsage;
    return;
  }
  if (!a.charts.empty() && !fs::is_directory(a.charts, ec)) {
    std::cerr << "psfcam view: --charts: " << a.charts << " is not a folder\n";
    exit_code = kExitUsage;
    return;
  }
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);  // before the server's threads start: they inherit it
  // The server's threads encode a PNG per request; OpenCV does that work on the calling thread, not
  // in its TBB pool, so no pool arena belongs to a server thread that ends before the process does.
  cv::setNumThreads(1);
  web::HttpOptions o;
  o.listen = a.listen;
  o.sessions_root = dir.parent_path();
  o.only_session = dir.filename().string();
  o.charts_dir = a.charts.empty() ? web::default_charts_dir() : fs::absolute(a.charts);
  o.info = {{"server", "psfcam view"}, {"token_required", false}};
  try {
    web::HttpServer server(o);
    server.start();
    const std::string url = server.url() + "#session=" + o.only_session;
    if (opts.json)
      std::cout << nlohmann::json{{"url", url}, {"session", o.only_session}}.dump() << std::endl;
    else
      std::cout << "viewer for " << dir.string() << " at " << url << " (Ctrl-C stops it)" << std::endl;
    if (!a.no_open) open_in_browser(url);
    wait_for_signal(set, a.for_s);
    server.stop();
    exit_code = kExitOk;
  } catch (const std::exception& e) {
    std::cerr << "psfcam view: " << e.what() << "\n";
    exit_code = kExitFailure;
  }
}

const CommandRegistrar kView("view", [](CLI::App& app, const GlobalOptions& opts, int& exit_code) {
  auto args = std::make_shared<ViewArgs>();
  CLI::App* cmd = app.add_subcommand("view", "serve a session folder to the browser viewer on localhost");
  cmd->add_option("session", args->session, "session folder (with meta.json)")->required();
  cmd->add_option("--listen", args->listen, "HOST:PORT to serve on (port 0: a free one)")
      ->capture_default_str();
  cmd->add_flag("--no-open", args->no_open, "only print the URL, do not open a browser");
  cmd->add_option("--for", args->for_s, "stop after this many seconds (default: at Ctrl-C)")
      ->check(CLI::NonNegativeNumber);
  cmd->add_option("--charts", args->charts,
                  "folder of the reference charts (default: the installed ones, share/psfcam/charts)");
  cmd->callback([args, &opts, &exit_code] { run(*args, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
