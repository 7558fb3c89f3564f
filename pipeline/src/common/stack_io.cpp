#include "psfcam/pipeline/stack_io.hpp"

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <fstream>
#include <limits>

namespace psfcam::pipeline {
namespace fs = std::filesystem;

namespace {

std::string lower_extension(const fs::path& p) {
  std::string ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
  return ext;
}

bool is_tiff(const fs::path& p) {
  const std::string ext = lower_extension(p);
  return ext == ".tif" || ext == ".tiff";
}

bool is_image_file(const fs::path& p) {
  const std::string ext = lower_extension(p);
  return is_tiff(p) || ext == ".png" || ext == ".jpg" || ext == ".jpeg";
}

nlohmann::json read_json_file(const fs::path& path) {
  std::ifstream in(path);
  if (!in) throw PipelineError(path.string(), "cannot open " + path.string());
  try {
    return nlohmann::json::parse(in);
  } catch (const nlohmann::json::exception& e) {
    throw PipelineError(path.string(), path.string() + " is not valid JSON: " + e.what());
  }
}

std::vector<cv::Mat> read_tiff_checked(const fs::path& path) {
  try {
    return imageio::read_tiff(path);
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError(path.string(), e.what());
  }
}

cv::Mat read_image_checked(const fs::path& path) {
  try {
    cv::Mat m = imageio::read_image(path);
    if (m.empty()) throw PipelineError(path.string(), path.string() + ": not a readable image");
    return m;
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError(path.string(), e.what());
  }
}

void check_frame(const cv::Mat& frame, const std::string& name) {
  const int depth = frame.depth();
  const int ch = frame.channels();
  if ((depth != CV_8U && depth != CV_16U) || (ch != 1 && ch != 3 && ch != 4))
    throw PipelineError(name, name + ": unsupported pixel type " + cv::typeToString(frame.type()) +
                                  " (expected 8 or 16-bit grey or colour)");
}

int bit_depth_from_meta(const nlohmann::json& meta) {
  const nlohmann::json* v = nullptr;
  if (meta.contains("rig") && meta["rig"].is_object() && meta["rig"].contains("sensor") &&
      meta["rig"]["sensor"].is_object() && meta["rig"]["sensor"].contains("bit_depth"))
    v = &meta["rig"]["sensor"]["bit_depth"];
  else if (meta.contains("bit_depth"))
    v = &meta["bit_depth"];
  if (v && v->is_number_integer()) return v->get<int>();
  return 0;
}

int bit_depth_from_data(const std::vector<cv::Mat>& frames) {
  double max_value = 0.0;
  for (const auto& f : frames) {
    double mx = 0.0;
    cv::minMaxLoc(f.reshape(1), nullptr, &mx);
    max_value = std::max(max_value, mx);
  }
  int bits = 8;
  while (bits < 16 && max_value > std::ldexp(1.0, bits) - 1.0) ++bits;
  return bits;
}

}  // namespace

bool FocalStack::has_focus_distances() const {
  if (focus_distance_m.size() != frames.size() || frames.empty()) return false;
  return std::none_of(focus_distance_m.begin(), focus_distance_m.end(),
                      [](double z) { return std::isnan(z); });
}

std::vector<double> focus_distances_from_meta(const nlohmann::json& meta, int frame_count,
                                              const std::string& meta_name) {
  std::vector<double> z(static_cast<std::size_t>(frame_count), std::numeric_limits<double>::quiet_NaN());
  if (!meta.is_object() || !meta.contains("frames")) return z;
  const auto& frames = meta["frames"];
  if (!frames.is_array())
    throw PipelineError(meta_name + ":frames", meta_name + ": \"frames\" must be an array");
  if (static_cast<int>(frames.size()) != frame_count)
    throw PipelineError(meta_name + ":frames", meta_name + " describes " + std::to_string(frames.size()) +
                                                   " frames but the stack has " +
                                                   std::to_string(frame_count));
  for (int i = 0; i < frame_count; ++i) {
    const auto& f = frames[static_cast<std::size_t>(i)];
    const std::string field = meta_name + ":frames[" + std::to_string(i) + "].focus_distance_m";
    if (!f.is_object()) throw PipelineError(field, field + ": frame entry must be an object");
    if (f.contains("focus_distance_m") && f["focus_distance_m"].is_number()) {
      const double v = f["focus_distance_m"].get<double>();
      if (!(v > 0.0)) throw PipelineError(field, field + " must be > 0 metres, got " + std::to_string(v));
      z[static_cast<std::size_t>(i)] = v;
    } else if (f.contains("focus_distance_m") && !f["focus_distance_m"].is_null()) {
      throw PipelineError(field, field + " must be a number or null");
    } else if (f.value("focus_at_infinity", false)) {
      z[static_cast<std::size_t>(i)] = std::numeric_limits<double>::infinity();
    }
  }
  return z;
}

FocalStack load_stack(const fs::path& path, int min_frames) {
  FocalStack stack;
  stack.source = path;
  fs::path meta_path;
  std::vector<std::string> names;  // per frame, for error messages
  if (!fs::exists(path)) throw PipelineError("input", path.string() + ": no such file or folder");

  if (fs::is_directory(path)) {
    if (fs::exists(path / "frames.tif")) {
      stack.frames = read_tiff_checked(path / "frames.tif");
      for (std::size_t i = 0; i < stack.frames.size(); ++i)
        names.push_back((path / "frames.tif").string() + " page " + std::to_string(i));
    } else {
      std::vector<fs::path> files;
      for (const auto& e : fs::directory_iterator(path))
        if (e.is_regular_file() && is_image_file(e.path())) files.push_back(e.path());
      std::sort(files.begin(), files.end());
      for (const auto& f : files) {
        if (is_tiff(f)) {
          // A multi-page TIFF in a folder of images is ambiguous; take its first page only.
          auto pages = read_tiff_checked(f);
          stack.frames.push_back(pages.front());
        } else {
          stack.frames.push_back(read_image_checked(f));
        }
        names.push_back(f.string());
      }
    }
    if (fs::exists(path / "meta.json")) meta_path = path / "meta.json";
  } else if (is_tiff(path)) {
    stack.frames = read_tiff_checked(path);
    for (std::size_t i = 0; i < stack.frames.size(); ++i)
      names.push_back(path.string() + " page " + std::to_string(i));
    const fs::path beside = path.parent_path() / "meta.json";
    if (fs::exists(beside)) meta_path = beside;
  } else {
    throw PipelineError("input", path.string() +
                                     ": expected a session folder, a folder of images or a TIFF stack");
  }

  if (stack.size() < min_frames)
    throw PipelineError("input", path.string() + ": a stack needs at least " + std::to_string(min_frames) +
                                     " frames, found " + std::to_string(stack.size()));
  for (int i = 0; i < stack.size(); ++i) {
    auto& f = stack.frames[static_cast<std::size_t>(i)];
    check_frame(f, names[static_cast<std::size_t>(i)]);
    if (f.channels() == 4) cv::cvtColor(f, f, cv::COLOR_BGRA2BGR);
    const auto& f0 = stack.frames.front();
    if (f.size() != f0.size() || f.type() != f0.type())
      throw PipelineError(names[static_cast<std::size_t>(i)],
                          names[static_cast<std::size_t>(i)] + " is " + std::to_string(f.cols) + "x" +
                              std::to_string(f.rows) + " " + cv::typeToString(f.type()) + " but " +
                              names.front() + " is " + std::to_string(f0.cols) + "x" +
                              std::to_string(f0.rows) + " " + cv::typeToString(f0.type()) +
                              " (all frames must match)");
  }

  if (!meta_path.empty()) {
    stack.meta_path = meta_path;
    stack.meta = read_json_file(meta_path);
    if (!stack.meta.is_object())
      throw PipelineError(meta_path.string(), meta_path.string() + " must hold a JSON object");
  }
  stack.focus_distance_m = focus_distances_from_meta(stack.meta, stack.size(), meta_path.string());

  const int container_bits = stack.frames.front().depth() == CV_8U ? 8 : 16;
  const int meta_bits = bit_depth_from_meta(stack.meta);
  if (meta_bits != 0) {
    if (meta_bits < 1 || meta_bits > container_bits)
      throw PipelineError(meta_path.string() + ":bit_depth",
                          "bit depth " + std::to_string(meta_bits) + " does not fit " +
                              std::to_string(container_bits) + "-bit frames");
    stack.bit_depth = meta_bits;
  } else {
    stack.bit_depth = container_bits == 8 ? 8 : bit_depth_from_data(stack.frames);
  }
  return stack;
}

FocalStack load_session_meta(const fs::path& session_dir, int frame_count) {
  FocalStack stack;
  stack.source = session_dir;
  stack.meta_path = session_dir / "meta.json";
  if (!fs::exists(stack.meta_path))
    throw PipelineError(stack.meta_path.string(), stack.meta_path.string() + " is missing");
  stack.meta = read_json_file(stack.meta_path);
  if (!stack.meta.is_object())
    throw PipelineError(stack.meta_path.string(), stack.meta_path.string() + " must hold a JSON object");
  stack.focus_distance_m = focus_distances_from_meta(stack.meta, frame_count, stack.meta_path.string());
  stack.bit_depth = bit_depth_from_meta(stack.meta);
  return stack;
}

void to_unit_grey(const cv::Mat& frame, int bit_depth, cv::Mat& out) {
  const double scale = frame.depth() == CV_32F ? 1.0 : 1.0 / (std::ldexp(1.0, bit_depth) - 1.0);
  if (frame.channels() == 1) {
    frame.convertTo(out, CV_32F, scale);
    return;
  }
  cv::Mat grey;
  cv::cvtColor(frame, grey, frame.channels() == 4 ? cv::COLOR_BGRA2GRAY : cv::COLOR_BGR2GRAY);
  grey.convertTo(out, CV_32F, scale);
}

cv::Mat to_unit_grey(const cv::Mat& frame, int bit_depth) {
  cv::Mat out;
  to_unit_grey(frame, bit_depth, out);
  return out;
}

}  // namespace psfcam::pipeline
