#pragma once
// The read-only REST view of session folders (docs/viewer.md "REST"): the session list, a
// session's meta.json and files, its PNG previews, its frames by index as PNG or 16-bit TIFF, its
// float maps as raw float32 and its refocus plan. Pure request → reply, no sockets, so it is tested
// without a server. Every name in a request is checked against a fixed pattern before it touches
// the file system, and the resolved folder must lie inside the root (symlinks followed).

#include <filesystem>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <string_view>
#include <vector>

namespace psfcam::web {

struct Reply {
  int status = 200;
  std::string content_type = "application/json";
  std::string body;
  bool cacheable = false;  // the content cannot change any more (a finished session's file)
};

// A JSON error reply {"error": {"status", "message", "field"}}.
Reply error_reply(int status, const std::string& message, const std::string& field = {});

class SessionView {
 public:
  // `root`: the folder holding session folders (the daemon's <data_dir>/sessions). `only`: when not
  // empty, the one session id that is served (psfcam view).
  explicit SessionView(std::filesystem::path root, std::string only = {});

  // `path` and `query` of a GET under /api/sessions (e.g. "/api/sessions/ID/frames/3.png", "scale=4").
  Reply get(std::string_view path, std::string_view query) const;

 private:
  Reply list() const;
  Reply describe(const std::string& id) const;
  Reply file(const std::string& id, const std::string& name) const;
  Reply frame(const std::string& id, const std::string& name, std::string_view query) const;
  Reply map(const std::string& id, const std::string& name) const;
  Reply image(const std::string& id, const std::string& name, std::string_view query) const;
  Reply refocus(const std::string& id, std::string_view query) const;
  // The session's folder; throws Refused (404/400) for an id that is not one of the root's sessions.
  std::filesystem::path folder(const std::string& id) const;
  // The frames of a session (frames.tif, or the pages of frames.tif.partial written so far).
  std::shared_ptr<const std::vector<cv::Mat>> frames(const std::filesystem::path& dir, bool* complete) const;

  std::filesystem::path root_;
  std::string only_;
  struct Cache {
    std::filesystem::path file;
    std::uintmax_t size = 0;
    std::filesystem::file_time_type mtime;
    std::shared_ptr<const std::vector<cv::Mat>> frames;
  };
  mutable std::mutex m_;
  mutable Cache cache_;
};

// An 8-bit image for the browser: float images are taken as 0..1, 16-bit ones scaled so that
// `white` maps to 255; `scale` >= 1 shrinks both sides by that factor (area average).
cv::Mat to_display8(const cv::Mat& image, double white, int scale);

// A float map as the page reads it: little-endian uint32 width, uint32 height, then width*height
// float32 values row by row (NaN = unknown).
std::string encode_f32(const cv::Mat& map);

}  // namespace psfcam::web
