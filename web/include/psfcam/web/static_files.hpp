#pragma once
// The viewer's static files (web/static), embedded in the binary at build time.

#include <string_view>
#include <vector>

namespace psfcam::web {

struct StaticFile {
  std::string_view name;          // file name, e.g. "app.js" (served as /app.js; index.html also as /)
  std::string_view content_type;  // e.g. "text/javascript; charset=utf-8"
  std::string_view bytes;
};

const std::vector<StaticFile>& static_files();

}  // namespace psfcam::web
