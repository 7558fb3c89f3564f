#include "cli_util.hpp"

#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cstdio>
#include <iostream>
#include <stdexcept>

#include "psfcam/pipeline/presets.hpp"

namespace psfcam::tools {

nlohmann::json parse_set(const std::vector<std::string>& pairs) {
  nlohmann::json out = nlohmann::json::object();
  for (const auto& kv : pairs) {
    const auto eq = kv.find('=');
    if (eq == std::string::npos || eq == 0)
      throw std::invalid_argument("--set " + kv + ": expected key=value");
    const std::string key = kv.substr(0, eq), text = kv.substr(eq + 1);
    nlohmann::json value = nlohmann::json::parse(text, nullptr, false);
    if (value.is_discarded()) value = text;
    nlohmann::json* node = &out;
    std::size_t start = 0;
    for (;;) {
      const auto dot = key.find('.', start);
      const std::string part = key.substr(start, dot == std::string::npos ? std::string::npos : dot - start);
      if (part.empty()) throw std::invalid_argument("--set " + kv + ": empty key part");
      if (dot == std::string::npos) {
        (*node)[part] = value;
        break;
      }
      if (!node->contains(part) || !(*node)[part].is_object()) (*node)[part] = nlohmann::json::object();
      node = &(*node)[part];
      start = dot + 1;
    }
  }
  return out;
}

void add_preset_option(CLI::App* sub, std::string& preset) {
  sub->add_option("--preset", preset,
                  "named parameter set: fast, balanced (the defaults) or best; --set keys override it "
                  "(docs/results/frontier/)")
      ->check(CLI::IsMember(pipeline::preset_names()));
}

nlohmann::json with_preset(nlohmann::json params, const std::string& preset) {
  if (preset.empty()) return params;
  if (params.contains("preset") && params["preset"] != preset)
    throw std::invalid_argument("--preset " + preset + " and --set preset=" + params["preset"].dump() +
                                " disagree: give one");
  params["preset"] = preset;
  return params;
}

void ProgressBar::update(double fraction, const std::string& label) {
  if (!enabled_) return;
  fraction = std::clamp(fraction, 0.0, 1.0);
  const int width = 30, filled = static_cast<int>(fraction * width + 0.5);
  std::string bar(static_cast<std::size_t>(filled), '#');
  bar.append(static_cast<std::size_t>(width - filled), '.');
  std::fprintf(stderr, "\r[%s] %3d %%  %-30.30s", bar.c_str(), static_cast<int>(fraction * 100 + 0.5),
               label.c_str());
  std::fflush(stderr);
  drawn_ = true;
}

void ProgressBar::finish() {
  if (enabled_ && drawn_) {
    std::fputc('\n', stderr);
    drawn_ = false;
  }
}

void warn_regime(const nlohmann::json& report, const std::string& command) {
  if (!report.contains("regime") || report["regime"].value("state", "") != "out_of_range") return;
  for (const auto& r : report["regime"]["reasons"])
    std::cerr << command << ": warning: out of range: " << r.get<std::string>() << "\n";
}

}  // namespace psfcam::tools
