#pragma once
// Helpers shared by psfcam subcommands: --set k=v parsing, progress bar, printing.

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace CLI {
class App;
}

namespace psfcam::tools {

// "k=v" pairs into an object; v is parsed as JSON when it is valid JSON (numbers, true, null,
// arrays), else taken as a string. Dotted keys nest ("a.b=1" → {"a":{"b":1}}). Throws
// std::invalid_argument naming the bad pair.
nlohmann::json parse_set(const std::vector<std::string>& pairs);

// `--preset NAME` (fast, balanced, best: pipeline/presets.hpp) on a command that takes a mode's
// parameters.
void add_preset_option(CLI::App* sub, std::string& preset);
// `params` with "preset" set to `preset` when it is given; a `--set preset=` that names another
// preset is std::invalid_argument.
nlohmann::json with_preset(nlohmann::json params, const std::string& preset);

// A report whose regime is out_of_range (docs/methods.md §6): one warning line per reason on
// stderr, whatever the output format, so a script sees it too.
void warn_regime(const nlohmann::json& report, const std::string& command);

// A one-line progress bar on stderr: "[#####.....]  42 %  stage".
class ProgressBar {
 public:
  explicit ProgressBar(bool enabled) : enabled_(enabled) {}
  ~ProgressBar() { finish(); }
  void update(double fraction, const std::string& label);
  void finish();

 private:
  bool enabled_;
  bool drawn_ = false;
};

}  // namespace psfcam::tools
