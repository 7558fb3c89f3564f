#include "commands.hpp"

namespace psfcam::tools {
namespace {
std::vector<std::pair<std::string, CommandSetup>>& registry() {
  static std::vector<std::pair<std::string, CommandSetup>> commands;
  return commands;
}
}  // namespace

CommandRegistrar::CommandRegistrar(const char* name, CommandSetup setup) {
  registry().emplace_back(name, std::move(setup));
}

const std::vector<std::pair<std::string, CommandSetup>>& registered_commands() { return registry(); }

}  // namespace psfcam::tools
