// psfcam params MODE: a mode's parameters as declared in its table (key, default, unit, allowed
// values, meaning) — the markdown table of its README, or with --json the schema fragment.
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "commands.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

namespace psfcam::tools {
namespace {

const CommandRegistrar kParams("params", [](CLI::App& app, const GlobalOptions& opts, int& exit_code) {
  auto mode = std::make_shared<std::string>();
  CLI::App* cmd =
      app.add_subcommand("params", "a mode's parameters (--set k=v): default, unit, allowed values, meaning");
  cmd->add_option("mode", *mode, "pipeline mode")->required()->check(CLI::IsMember({"sweep"}));
  cmd->callback([mode, &opts, &exit_code] {
    const auto& table = pipeline::sweep::sweep_param_table();
    if (opts.json)
      std::cout << table.schema().dump(2) << "\n";
    else
      std::cout << table.markdown();
    exit_code = kExitOk;
  });
});

}  // namespace
}  // namespace psfcam::tools
