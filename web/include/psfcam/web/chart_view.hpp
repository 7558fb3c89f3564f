#pragma once
// The read-only view of the reference charts (docs/viewer.md "Charts"): the measured charts of
// docs/results (speed against accuracy, breakdown maps, calibration), shipped with the program in
// one flat folder as <name>.png with an index.json (docs/results/charts.json: groups, and per chart
// its group, mode, title and caption). Only regular .png files directly in that folder are served,
// by names of a fixed pattern, never through a symlink, at most kMaxChartBytes; a name that is
// missing and one that is not allowed get the same 404. Pure request → reply, tested without sockets.

#include <cstddef>
#include <filesystem>
#include <string_view>

#include "psfcam/web/session_view.hpp"

namespace psfcam::web {

inline constexpr std::size_t kMaxChartBytes = 8u << 20;  // one chart PNG
inline constexpr std::size_t kMaxIndexBytes = 1u << 20;  // index.json

class ChartView {
 public:
  // `dir`: the charts folder; empty or missing, the list is empty and every chart is not found.
  explicit ChartView(std::filesystem::path dir);

  // `path` of a GET under /api/charts: "/api/charts" (the list) or "/api/charts/NAME.png".
  Reply get(std::string_view path) const;

  // The reply to every chart that is missing or not allowed (one body, whatever the reason).
  static Reply not_found();

 private:
  Reply list() const;
  Reply png(std::string_view file) const;

  std::filesystem::path dir_;
};

// A chart file name the view serves: [a-z0-9][a-z0-9_-]{0,63}.png.
bool chart_file_name(std::string_view name);

// Where the charts are when no folder is configured: <dir of the running executable>/../share/psfcam/charts
// (the build tree's copy, or an install under any prefix), else /usr/share/psfcam/charts; empty when
// neither is a folder.
std::filesystem::path default_charts_dir();

}  // namespace psfcam::web
