#pragma once
// Subcommands of `psfcam` register themselves: each tools/cmd_*.cpp defines a static
// CommandRegistrar, so a command is added by adding its file (no central list to edit).

#include <CLI/CLI.hpp>
#include <functional>
#include <string>
#include <vector>

namespace psfcam::tools {

// Exit codes (documented in README.md "Using it" and tools/README.md).
enum ExitCode : int {
  kExitOk = 0,
  kExitFailure = 1,      // the work ran and failed (pipeline error, bad file)
  kExitUsage = 2,        // bad command line
  kExitDaemonError = 3,  // the daemon answered with an error
  kExitConnection = 4,   // could not reach the daemon / connection lost
};

struct GlobalOptions {
  std::string socket_path;  // --socket
  bool json = false;        // --json: machine-readable output
  bool quiet = false;       // --quiet: no progress bars
};

// Adds one subcommand to `app`. The callback stores the command's exit code in `exit_code`.
using CommandSetup = std::function<void(CLI::App& app, const GlobalOptions& opts, int& exit_code)>;

struct CommandRegistrar {
  CommandRegistrar(const char* name, CommandSetup setup);
};

const std::vector<std::pair<std::string, CommandSetup>>& registered_commands();

}  // namespace psfcam::tools
