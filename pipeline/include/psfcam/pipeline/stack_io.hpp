#pragma once
// Loading image stacks for the pipelines: a session folder (frames.tif + meta.json), a multi-page
// TIFF, or a folder of single images (PNG, JPEG, TIFF) taken in name order. Frames keep the type
// they had on disk; to_unit_grey() gives the CV_32F 0..1 grey image the stages work on.

#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <vector>

namespace psfcam::pipeline {

struct FocalStack {
  std::vector<cv::Mat> frames;  // CV_8U/CV_16U, 1 or 3 channels, all the same size and type
  // Object distance in focus per frame (metres); NaN = unknown, +inf = focused at infinity.
  std::vector<double> focus_distance_m;
  // Significant bits of the sensor data (e.g. 12 for 12-bit data stored in 16-bit pages): from
  // meta.json ("rig.sensor.bit_depth" or "bit_depth") when present, otherwise the smallest bit
  // count that holds the stack's largest value (at least 8).
  int bit_depth = 8;
  std::filesystem::path source;     // what was loaded
  std::filesystem::path meta_path;  // meta.json used, empty when none
  nlohmann::json meta = nlohmann::json::object();
  bool colour = false;  // the stored frames are colour (load_stack_unit_grey: converted to grey)

  int size() const { return static_cast<int>(frames.size()); }
  // True when every frame has a known focus distance.
  bool has_focus_distances() const;
};

// `path` is a session folder (frames.tif + meta.json), a folder of images, or a TIFF file (a
// meta.json beside it is used when present). Throws PipelineError naming the file for a missing or
// unreadable file, frames of different size or type, fewer than `min_frames` frames, or a meta.json
// whose frame count or focus distances do not fit the stack.
FocalStack load_stack(const std::filesystem::path& path, int min_frames = 2);

// load_stack() with every frame as to_unit_grey() gives it (CV_32F grey, 0..1 of bit_depth), made
// as each page is read: a TIFF stack (a session's frames.tif, or a TIFF file) never holds more than
// one page in its stored type, so the float stack is the only copy in memory and the pages' buffers
// are reused page after page. A folder of single images is loaded by load_stack() and converted.
// Same errors as load_stack.
FocalStack load_stack_unit_grey(const std::filesystem::path& path, int min_frames = 2);

// A session's meta.json alone (no frames): focus distances and bit depth for `frame_count` frames
// that are already in memory (the daemon's streamed capture). Same errors as load_stack.
FocalStack load_session_meta(const std::filesystem::path& session_dir, int frame_count);
// The same from `meta`, the session's meta.json as it is being written (the daemon's capture
// hands it over while the file is still being synced); `meta_path` names it in errors.
FocalStack session_meta_from(const nlohmann::json& meta, const std::filesystem::path& meta_path,
                             int frame_count);

// focus distances from a meta.json object ("frames[].focus_distance_m"; null with
// "focus_at_infinity": true = +inf; null or missing = NaN). Throws PipelineError for a count that
// differs from `frame_count` or a non-positive distance.
std::vector<double> focus_distances_from_meta(const nlohmann::json& meta, int frame_count,
                                              const std::string& meta_name);

// Grey CV_32F in 0..1: colour is converted with the usual luma weights, integers are divided by
// 2^bit_depth - 1 (so 12-bit data in 16-bit pages spans 0..1).
cv::Mat to_unit_grey(const cv::Mat& frame, int bit_depth);
void to_unit_grey(const cv::Mat& frame, int bit_depth, cv::Mat& out);

}  // namespace psfcam::pipeline
