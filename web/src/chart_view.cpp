#include "psfcam/web/chart_view.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdint>
#include <cstring>
#include <optional>
#include <set>
#include <string>
#include <vector>

namespace psfcam::web {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

constexpr std::string_view kPrefix = "/api/charts";
constexpr std::string_view kPngSignature = "\x89PNG\r\n\x1a\n";

bool chart_char(char c) { return (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '_' || c == '-'; }

// The first `read_at_most` bytes of `name` directly in `dir` and its size, when it is a regular file
// (not a symlink, FIFO or device) of at most `limit` bytes; nothing otherwise. O_NOFOLLOW refuses a
// symlink as the last component, O_NONBLOCK keeps a FIFO from blocking the open, and fstat judges
// the file that was opened.
struct PlainFile {
  std::size_t size = 0;
  std::string bytes;
};
std::optional<PlainFile> read_plain_file(const fs::path& dir, const std::string& name, std::size_t limit,
                                         std::size_t read_at_most = SIZE_MAX) {
  if (dir.empty()) return std::nullopt;
  const int fd = ::open((dir / name).c_str(), O_RDONLY | O_NOFOLLOW | O_NONBLOCK | O_CLOEXEC);
  if (fd < 0) return std::nullopt;
  struct FdCloser {
    int fd;
    ~FdCloser() { ::close(fd); }
  } closer{fd};
  struct stat st {};
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode) || st.st_size < 0 ||
      static_cast<std::uintmax_t>(st.st_size) > limit)
    return std::nullopt;
  PlainFile out;
  out.size = static_cast<std::size_t>(st.st_size);
  out.bytes.assign(std::min(out.size, read_at_most), '\0');
  std::size_t got = 0;
  while (got < out.bytes.size()) {
    const ssize_t n = ::read(fd, out.bytes.data() + got, out.bytes.size() - got);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) return std::nullopt;  // shrank while read, or an error
    got += static_cast<std::size_t>(n);
  }
  return out;
}

// A servable chart: a plain file (above) that starts with the PNG signature.
std::optional<PlainFile> read_chart(const fs::path& dir, const std::string& file, bool whole) {
  auto f = read_plain_file(dir, file, kMaxChartBytes, whole ? SIZE_MAX : kPngSignature.size());
  if (!f || f->bytes.compare(0, kPngSignature.size(), kPngSignature) != 0) return std::nullopt;
  return f;
}

std::string text_field(const json& j, const char* key) {
  return j.contains(key) && j[key].is_string() ? j[key].get<std::string>() : std::string();
}

}  // namespace

bool chart_file_name(std::string_view name) {
  constexpr std::string_view ext = ".png";
  if (name.size() <= ext.size() || name.size() > 64 + ext.size()) return false;
  if (name.substr(name.size() - ext.size()) != ext) return false;
  const std::string_view stem = name.substr(0, name.size() - ext.size());
  if (stem.front() == '_' || stem.front() == '-') return false;
  return std::all_of(stem.begin(), stem.end(), chart_char);
}

ChartView::ChartView(fs::path dir) : dir_(std::move(dir)) {}

Reply ChartView::not_found() { return error_reply(404, "no such chart", "chart"); }

Reply ChartView::get(std::string_view path) const {
  if (path == kPrefix || path == "/api/charts/") return list();
  if (path.substr(0, kPrefix.size() + 1) != "/api/charts/") return not_found();
  return png(path.substr(kPrefix.size() + 1));
}

Reply ChartView::png(std::string_view file) const {
  if (!chart_file_name(file)) return not_found();
  auto chart = read_chart(dir_, std::string(file), /*whole=*/true);
  if (!chart) return not_found();
  return {200, "image/png", std::move(chart->bytes), true};
}

// {"dir_found", "groups": [{group, title}], "charts": [{name, file, url, group, mode, title, caption,
// source, bytes}]}: the index's charts that can be served, in its order, then any other servable PNG
// of the folder (group "other", no caption).
Reply ChartView::list() const {
  json groups = json::array(), charts = json::array();
  std::error_code ec;
  const bool found = !dir_.empty() && fs::is_directory(dir_, ec);
  std::set<std::string> listed;
  auto add = [&](const std::string& file, const json& entry) {
    if (!chart_file_name(file) || listed.count(file)) return;
    const auto chart = read_chart(dir_, file, /*whole=*/false);
    if (!chart) return;
    listed.insert(file);
    const std::string stem = file.substr(0, file.size() - 4);
    const std::string group = text_field(entry, "group");
    charts.push_back({{"name", stem},
                      {"file", file},
                      {"url", std::string(kPrefix) + "/" + file},
                      {"group", group.empty() ? "other" : group},
                      {"mode", text_field(entry, "mode")},
                      {"title", text_field(entry, "title").empty() ? stem : text_field(entry, "title")},
                      {"caption", text_field(entry, "caption")},
                      {"source", text_field(entry, "source")},
                      {"bytes", chart->size}});
  };
  if (found) {
    if (const auto text = read_plain_file(dir_, "index.json", kMaxIndexBytes)) {
      const json index = json::parse(text->bytes, nullptr, /*allow_exceptions=*/false);
      if (index.is_object()) {
        if (index.contains("groups") && index["groups"].is_array())
          for (const auto& g : index["groups"])
            if (g.is_object() && !text_field(g, "group").empty())
              groups.push_back({{"group", text_field(g, "group")}, {"title", text_field(g, "title")}});
        if (index.contains("charts") && index["charts"].is_array())
          for (const auto& c : index["charts"])
            if (c.is_object()) add(text_field(c, "name") + ".png", c);
      }
    }
    std::vector<std::string> others;
    for (const auto& entry : fs::directory_iterator(dir_, ec)) {
      const std::string name = entry.path().filename().string();
      if (chart_file_name(name) && !listed.count(name)) others.push_back(name);
    }
    std::sort(others.begin(), others.end());
    for (const auto& name : others) add(name, json::object());
    if (std::any_of(charts.begin(), charts.end(), [](const json& c) { return c["group"] == "other"; }))
      groups.push_back({{"group", "other"}, {"title", "Other charts in the folder"}});
  }
  return {200, "application/json", json{{"dir_found", found}, {"groups", groups}, {"charts", charts}}.dump(),
          false};
}

fs::path default_charts_dir() {
  std::error_code ec;
  const fs::path exe = fs::read_symlink("/proc/self/exe", ec);
  if (!ec) {
    const fs::path beside = exe.parent_path().parent_path() / "share" / "psfcam" / "charts";
    if (fs::is_directory(beside, ec)) return beside;
  }
  const fs::path system = "/usr/share/psfcam/charts";
  if (fs::is_directory(system, ec)) return system;
  return {};
}

}  // namespace psfcam::web
