// psfcam: command-line client of psfcamd and offline processor. Subcommands register themselves
// (commands.hpp); the daemon-client commands are in cmd_client.cpp.
#include <cstdlib>
#include <iostream>
#include <map>
#include <sstream>

#include "commands.hpp"
#include "psfcam/pipeline/allocator.hpp"

int main(int argc, char** argv) {
  using namespace psfcam::tools;
  psfcam::pipeline::keep_freed_buffers();
  CLI::App app{"psfcam: drive psfcamd and run the psfcam pipelines offline"};
  app.require_subcommand(1);
  GlobalOptions opts;
  const char* env_socket = std::getenv("PSFCAM_SOCKET");
  opts.socket_path = env_socket ? env_socket : "/run/psfcamd/psfcamd.sock";
  app.add_option("--socket", opts.socket_path, "daemon socket (or tcp:HOST:PORT); env PSFCAM_SOCKET")
      ->capture_default_str();
  app.add_flag("--json", opts.json, "machine-readable output");
  app.add_flag("-q,--quiet", opts.quiet, "no progress bars");
  int exit_code = kExitOk;

  // Nested names ("process sweep") hang under a shared parent subcommand.
  std::map<std::string, CLI::App*> parents;
  for (const auto& [name, setup] : registered_commands()) {
    std::istringstream words(name);
    std::string first, second;
    words >> first >> second;
    if (second.empty()) {
      setup(app, opts, exit_code);
      continue;
    }
    auto it = parents.find(first);
    if (it == parents.end()) {
      CLI::App* p =
          app.add_subcommand(first, first == "process"    ? "run a pipeline offline on files"
                                    : first == "aperture" ? "evaluate and optimise aperture patterns"
                                    : first == "design"   ? "design calculators"
                                                          : first);
      p->require_subcommand(1);
      it = parents.emplace(first, p).first;
    }
    setup(*it->second, opts, exit_code);
  }
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? kExitOk : kExitUsage;
  }
  return exit_code;
}
