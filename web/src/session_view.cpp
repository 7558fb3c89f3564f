#include "psfcam/web/session_view.hpp"

#include <algorithm>
#include <cctype>
#include <charconv>
#include <cmath>
#include <cstring>
#include <fstream>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/refocus.hpp"

namespace psfcam::web {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

// A request the view refuses: HTTP status, message and the request part it names.
struct Refused {
  int status;
  std::string message;
  std::string field;
};

// Session ids, file and map names: letters, digits, '-', '_', '.', not starting with '.'.
bool plain_name(const std::string& s) {
  if (s.empty() || s.size() > 128 || s[0] == '.') return false;
  return std::all_of(s.begin(), s.end(),
                     [](unsigned char c) { return std::isalnum(c) || c == '_' || c == '-' || c == '.'; });
}

std::vector<std::string> split_path(std::string_view path) {
  std::vector<std::string> parts;
  std::size_t i = 0;
  while (i < path.size()) {
    const std::size_t j = path.find('/', i);
    const std::size_t end = j == std::string_view::npos ? path.size() : j;
    if (end > i) parts.emplace_back(path.substr(i, end - i));
    i = end + 1;
  }
  return parts;
}

// The integer query parameter `key` in [lo, hi], or `fallback` when absent.
int query_int(std::string_view query, const std::string& key, int fallback, int lo, int hi) {
  std::size_t i = 0;
  while (i <= query.size()) {
    const std::size_t j = std::min(query.find('&', i), query.size());
    const std::string_view kv = query.substr(i, j - i);
    const std::size_t eq = kv.find('=');
    if (eq != std::string_view::npos && kv.substr(0, eq) == key) {
      const std::string_view v = kv.substr(eq + 1);
      int out = 0;
      const auto [p, ec] = std::from_chars(v.data(), v.data() + v.size(), out);
      if (ec != std::errc() || p != v.data() + v.size() || out < lo || out > hi)
        throw Refused{
            400, key + ": expected an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]",
            key};
      return out;
    }
    i = j + 1;
  }
  return fallback;
}

json read_json(const fs::path& file) {
  std::ifstream in(file);
  if (!in) throw Refused{404, "no " + file.filename().string() + " in this session", "file"};
  try {
    return json::parse(in);
  } catch (const json::exception& e) {
    throw Refused{500, file.filename().string() + " is not valid JSON: " + e.what(), "file"};
  }
}

Reply png_reply(const cv::Mat& img8, bool cacheable) {
  return {200, "image/png", imageio::encode_png(img8, 1), cacheable};
}

// The value a 16-bit frame reaches at full scale: the rig's sensor bit depth as stored in meta.json.
double white_level(const json& meta) {
  const int bits = meta.contains("rig") ? meta["rig"].value("/optics/bit_depth"_json_pointer, 16) : 16;
  return std::ldexp(1.0, std::clamp(bits, 1, 16)) - 1.0;
}

const std::vector<std::string>& map_names() {
  static const std::vector<std::string> names{"index", "depth", "confidence", "blur", "diffusion"};
  return names;
}

}  // namespace

Reply error_reply(int status, const std::string& message, const std::string& field) {
  json e{{"status", status}, {"message", message}};
  if (!field.empty()) e["field"] = field;
  return {status, "application/json", json{{"error", e}}.dump(), false};
}

cv::Mat to_display8(const cv::Mat& image, double white, int scale) {
  cv::Mat src = image;
  if (scale > 1)
    cv::resize(image, src, cv::Size(std::max(1, image.cols / scale), std::max(1, image.rows / scale)), 0, 0,
               cv::INTER_AREA);
  cv::Mat out;
  if (src.depth() == CV_32F || src.depth() == CV_64F) {
    cv::Mat clean = src.clone();
    cv::patchNaNs(clean, 0.0);
    clean.convertTo(out, CV_8U, 255.0);
  } else if (src.depth() == CV_16U) {
    src.convertTo(out, CV_8U, 255.0 / std::max(1.0, white));
  } else {
    src.convertTo(out, CV_8U);
  }
  return out;
}

std::string encode_f32(const cv::Mat& map) {
  cv::Mat f;
  map.convertTo(f, CV_32F);
  if (f.channels() != 1) throw Refused{500, "a float map has one channel", "file"};
  const std::uint32_t w = static_cast<std::uint32_t>(f.cols), h = static_cast<std::uint32_t>(f.rows);
  std::string out(8 + 4 * static_cast<std::size_t>(w) * h, '\0');
  // Little-endian on every platform psfcamd builds for (x86-64, aarch64).
  std::memcpy(out.data(), &w, 4);
  std::memcpy(out.data() + 4, &h, 4);
  for (int y = 0; y < f.rows; ++y)
    std::memcpy(out.data() + 8 + 4 * static_cast<std::size_t>(y) * w, f.ptr<float>(y), 4 * w);
  return out;
}

SessionView::SessionView(fs::path root, std::string only) : root_(std::move(root)), only_(std::move(only)) {}

Reply SessionView::get(std::string_view path, std::string_view query) const {
  try {
    const auto parts = split_path(path);  // "api", "sessions", id, kind, name
    if (parts.size() < 2 || parts[0] != "api" || parts[1] != "sessions")
      throw Refused{404, "no such resource", "path"};
    if (parts.size() == 2) return list();
    const std::string& id = parts[2];
    if (parts.size() == 3) return describe(id);
    if (parts.size() == 4 && parts[3] == "refocus") return refocus(id, query);
    if (parts.size() != 5) throw Refused{404, "no such resource", "path"};
    const std::string& kind = parts[3];
    if (!plain_name(parts[4]))
      throw Refused{400, "name: '" + parts[4] + "' is not a plain file name", "name"};
    if (kind == "files") return file(id, parts[4]);
    if (kind == "frames") return frame(id, parts[4], query);
    if (kind == "maps") return map(id, parts[4]);
    if (kind == "images") return image(id, parts[4], query);
    throw Refused{404, "no such resource '" + kind + "'", "path"};
  } catch (const Refused& r) {
    return error_reply(r.status, r.message, r.field);
  } catch (const imageio::ImageIoError& e) {
    return error_reply(500, e.what(), "file");
  } catch (const cv::Exception& e) {
    return error_reply(500, std::string("image: ") + e.what(), "file");
  }
}

fs::path SessionView::folder(const std::string& id) const {
  if (!plain_name(id)) throw Refused{400, "session: '" + id + "' is not a session id", "session"};
  if (!only_.empty() && id != only_)
    throw Refused{404, "no session '" + id + "' (this viewer serves " + only_ + ")", "session"};
  std::error_code ec;
  const fs::path root = fs::weakly_canonical(root_, ec);
  const fs::path dir = fs::weakly_canonical(root_ / id, ec);
  const auto [r, d] = std::mismatch(root.begin(), root.end(), dir.begin(), dir.end());
  if (ec || r != root.end() || !fs::is_regular_file(dir / "meta.json"))
    throw Refused{404, "no session '" + id + "'", "session"};
  return dir;
}

Reply SessionView::list() const {
  std::vector<json> rows;
  std::error_code ec;
  for (const auto& entry : fs::directory_iterator(root_, ec)) {
    const std::string id = entry.path().filename().string();
    if (!entry.is_directory() || !plain_name(id) || (!only_.empty() && id != only_)) continue;
    json meta;
    try {
      meta = read_json(entry.path() / "meta.json");
    } catch (const Refused&) {
      continue;
    }
    rows.push_back({{"session", id},
                    {"mode", meta.value("mode", "")},
                    {"status", meta.value("status", "")},
                    {"created", meta.value("created_realtime", "")},
                    {"frames", meta.contains("frames") ? meta["frames"].size() : 0},
                    {"has_index", fs::exists(entry.path() / "index.tif")}});
  }
  std::sort(rows.begin(), rows.end(),
            [](const json& a, const json& b) { return a["session"] > b["session"]; });
  return {200, "application/json", json(rows).dump(), false};
}

Reply SessionView::describe(const std::string& id) const {
  const fs::path dir = folder(id);
  json files = json::array();
  std::error_code ec;
  std::vector<fs::path> paths;
  for (const auto& f : fs::directory_iterator(dir, ec))
    if (f.is_regular_file()) paths.push_back(f.path());
  std::sort(paths.begin(), paths.end());
  for (const auto& p : paths)
    files.push_back({{"name", p.filename().string()}, {"bytes", fs::file_size(p, ec)}});
  json maps = json::array();
  for (const auto& m : map_names())
    if (fs::exists(dir / (m + ".tif"))) maps.push_back(m);
  json out{{"session", id}, {"meta", read_json(dir / "meta.json")}, {"files", files}, {"maps", maps}};
  if (fs::exists(dir / "report.json")) out["report"] = read_json(dir / "report.json");
  return {200, "application/json", out.dump(), false};
}

Reply SessionView::file(const std::string& id, const std::string& name) const {
  const fs::path dir = folder(id);
  const std::string ext = fs::path(name).extension().string();
  if (ext != ".png" && ext != ".json")
    throw Refused{403, "name: only the session's .png and .json files are served", "name"};
  std::ifstream in(dir / name, std::ios::binary);
  if (!in || !fs::is_regular_file(dir / name))
    throw Refused{404, "no file '" + name + "' in session " + id, "name"};
  std::ostringstream ss;
  ss << in.rdbuf();
  return {200, ext == ".png" ? "image/png" : "application/json", ss.str(), false};
}

std::shared_ptr<const std::vector<cv::Mat>> SessionView::frames(const fs::path& dir, bool* complete) const {
  fs::path file = dir / "frames.tif";
  *complete = fs::exists(file);
  if (!*complete) file = imageio::TiffAppender::partial_path(file);
  std::error_code ec;
  const auto size = fs::file_size(file, ec);
  if (ec) throw Refused{404, "this session has no frames yet", "index"};
  const auto mtime = fs::last_write_time(file, ec);
  std::lock_guard lk(m_);
  if (cache_.frames && cache_.file == file && cache_.size == size && cache_.mtime == mtime)
    return cache_.frames;
  std::shared_ptr<const std::vector<cv::Mat>> pages;
  try {
    pages = std::make_shared<const std::vector<cv::Mat>>(
        imageio::read_tiff(file, /*allow_truncated=*/!*complete));
  } catch (const imageio::ImageIoError&) {
    if (*complete) throw;
    // The capture is writing the stack: the partial file was renamed to frames.tif as the
    // capture ended (read that), or its first page is not whole yet ("not yet", not a failure).
    file = dir / "frames.tif";
    if (!fs::exists(file)) throw Refused{404, "this session's first frame is still being written", "index"};
    *complete = true;
    pages = std::make_shared<const std::vector<cv::Mat>>(imageio::read_tiff(file));
    cache_ = Cache{file, fs::file_size(file), fs::last_write_time(file), pages};
    return pages;
  }
  cache_ = Cache{file, size, mtime, pages};
  return pages;
}

Reply SessionView::frame(const std::string& id, const std::string& name, std::string_view query) const {
  const fs::path dir = folder(id);
  const std::string ext = fs::path(name).extension().string();
  const std::string stem = fs::path(name).stem().string();
  int index = -1;
  const auto [p, ec] = std::from_chars(stem.data(), stem.data() + stem.size(), index);
  if (ec != std::errc() || p != stem.data() + stem.size() || index < 0 || (ext != ".png" && ext != ".tif"))
    throw Refused{400, "frame: expected N.png or N.tif with a frame index N >= 0, got '" + name + "'",
                  "index"};
  bool complete = false;
  const auto pages = frames(dir, &complete);
  if (index >= static_cast<int>(pages->size()))
    throw Refused{404,
                  "frame " + std::to_string(index) + ": the session has " + std::to_string(pages->size()) +
                      " frames" + (complete ? "" : " so far"),
                  "index"};
  const cv::Mat& img = (*pages)[static_cast<std::size_t>(index)];
  const int scale = query_int(query, "scale", 1, 1, 16);
  if (ext == ".tif") {
    cv::Mat out = img;
    if (scale > 1)
      cv::resize(img, out, cv::Size(std::max(1, img.cols / scale), std::max(1, img.rows / scale)), 0, 0,
                 cv::INTER_AREA);
    return {200, "image/tiff", imageio::encode_tiff(out), complete};
  }
  return png_reply(to_display8(img, white_level(read_json(dir / "meta.json")), scale), complete);
}

Reply SessionView::map(const std::string& id, const std::string& name) const {
  const fs::path dir = folder(id);
  const std::string stem = fs::path(name).stem().string();
  if (fs::path(name).extension() != ".f32" ||
      std::find(map_names().begin(), map_names().end(), stem) == map_names().end())
    throw Refused{
        400, "map: expected one of index, depth, confidence, blur, diffusion with .f32, got '" + name + "'",
        "name"};
  if (!fs::exists(dir / (stem + ".tif")))
    throw Refused{404, "session " + id + " has no " + stem + " map", "name"};
  return {200, "application/octet-stream", encode_f32(imageio::read_tiff(dir / (stem + ".tif")).front()),
          false};
}

Reply SessionView::image(const std::string& id, const std::string& name, std::string_view query) const {
  const fs::path dir = folder(id);
  const std::string stem = fs::path(name).stem().string();
  if (fs::path(name).extension() != ".png" || (stem != "allfocus" && stem != "deblurred"))
    throw Refused{400, "image: expected allfocus.png or deblurred.png, got '" + name + "'", "name"};
  if (!fs::exists(dir / (stem + ".tif")))
    throw Refused{404, "session " + id + " has no " + stem + " image", "name"};
  const cv::Mat img = imageio::read_tiff(dir / (stem + ".tif")).front();
  return png_reply(
      to_display8(img, white_level(read_json(dir / "meta.json")), query_int(query, "scale", 1, 1, 16)),
      false);
}

Reply SessionView::refocus(const std::string& id, std::string_view query) const {
  const fs::path dir = folder(id);
  if (!fs::exists(dir / "index.tif"))
    throw Refused{404, "session " + id + " has no index map (run the pipeline first)", "session"};
  const cv::Mat index = imageio::read_tiff(dir / "index.tif").front();
  const int x = query_int(query, "x", -1, 0, 1 << 20), y = query_int(query, "y", -1, 0, 1 << 20);
  if (x < 0 || y < 0) throw Refused{400, "x, y: both are required", x < 0 ? "x" : "y"};
  const int current = query_int(query, "current", 0, 0, 1 << 20);
  try {
    const auto plan = pipeline::sweep::refocus_plan(index, current, x, y);
    return {200, "application/json", json{{"target", plan.target_frame}, {"frames", plan.frames}}.dump(),
            false};
  } catch (const pipeline::PipelineError& e) {
    throw Refused{400, e.what(), e.field()};
  }
}

}  // namespace psfcam::web
