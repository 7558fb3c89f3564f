#include "psfcam/pipeline/stack_io.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <fstream>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"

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

// Grey CV_32F = stored value × scale (colour through the luma weights first).
void convert_grey(const cv::Mat& frame, double scale, cv::Mat& out) {
  if (frame.channels() == 1) {
    // In bands of rows on the cores: a fresh frame's pages are faulted in as they are written, and
    // where the host must back them that costs more than the conversion (the same values).
    out.create(frame.size(), CV_32F);
    cv::parallel_for_(cv::Range(0, frame.rows), [&](const cv::Range& rows) {
      cv::Mat band = out.rowRange(rows.start, rows.end);
      frame.rowRange(rows.start, rows.end).convertTo(band, CV_32F, scale);
    });
    return;
  }
  cv::Mat grey;
  cv::cvtColor(frame, grey, frame.channels() == 4 ? cv::COLOR_BGRA2GRAY : cv::COLOR_BGR2GRAY);
  grey.convertTo(out, CV_32F, scale);
}

int bits_for(double max_value) {
  int bits = 8;
  while (bits < 16 && max_value > std::ldexp(1.0, bits) - 1.0) ++bits;
  return bits;
}

void check_frame(const cv::Mat& frame, const std::string& name) {
  const int depth = frame.depth();
  const int ch = frame.channels();
  if ((depth != CV_8U && depth != CV_16U) || (ch != 1 && ch != 3 && ch != 4))
    throw PipelineError(name, name + ": unsupported pixel type " + cv::typeToString(frame.type()) +
                                  " (expected 8 or 16-bit grey or colour)");
}

// The frames' significant bits: what the capture recorded (`bit_depth`, the camera's setting),
// else the rig profile's sensor or optics section; 0 when none says (then the data decides).
int bit_depth_from_meta(const nlohmann::json& meta) {
  auto from = [](const nlohmann::json& j, const char* section) -> const nlohmann::json* {
    if (!j.is_object() || !j.contains(section) || !j[section].is_object() ||
        !j[section].contains("bit_depth"))
      return nullptr;
    return &j[section]["bit_depth"];
  };
  const nlohmann::json* v = meta.contains("bit_depth") ? &meta["bit_depth"] : nullptr;
  const nlohmann::json rig = meta.value("rig", nlohmann::json::object());
  if (!v) v = from(rig, "sensor");
  if (!v) v = from(rig, "optics");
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
  return bits_for(max_value);
}

nlohmann::json read_meta_object(const fs::path& meta_path) {
  nlohmann::json meta = read_json_file(meta_path);
  if (!meta.is_object())
    throw PipelineError(meta_path.string(), meta_path.string() + " must hold a JSON object");
  return meta;
}

void check_meta_bits(int meta_bits, int container_bits, const fs::path& meta_path) {
  if (meta_bits < 1 || meta_bits > container_bits)
    throw PipelineError(meta_path.string() + ":bit_depth",
                        "bit depth " + std::to_string(meta_bits) + " does not fit " +
                            std::to_string(container_bits) + "-bit frames");
}

std::string mismatch_text(const std::string& name, const cv::Mat& f, const std::string& first_name,
                          cv::Size size0, int type0) {
  return name + " is " + std::to_string(f.cols) + "x" + std::to_string(f.rows) + " " +
         cv::typeToString(f.type()) + " but " + first_name + " is " + std::to_string(size0.width) + "x" +
         std::to_string(size0.height) + " " + cv::typeToString(type0) + " (all frames must match)";
}

// The input must exist; a name the system refuses (too long, a loop of links, no permission)
// is said in the system's words rather than thrown as a filesystem error.
void require_input(const fs::path& path) {
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (st.type() == fs::file_type::not_found)
    throw PipelineError("input", path.string() + ": no such file or folder");
  if (ec) throw PipelineError("input", path.string() + ": " + ec.message());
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
  require_input(path);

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
    throw PipelineError("input",
                        path.string() + ": expected a session folder, a folder of images or a TIFF stack");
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
      throw PipelineError(
          names[static_cast<std::size_t>(i)],
          mismatch_text(names[static_cast<std::size_t>(i)], f, names.front(), f0.size(), f0.type()));
  }

  if (!meta_path.empty()) {
    stack.meta_path = meta_path;
    stack.meta = read_meta_object(meta_path);
  }
  stack.focus_distance_m = focus_distances_from_meta(stack.meta, stack.size(), meta_path.string());
  stack.colour = stack.frames.front().channels() == 3;

  const int container_bits = stack.frames.front().depth() == CV_8U ? 8 : 16;
  const int meta_bits = bit_depth_from_meta(stack.meta);
  if (meta_bits != 0) {
    check_meta_bits(meta_bits, container_bits, meta_path);
    stack.bit_depth = meta_bits;
  } else {
    stack.bit_depth = container_bits == 8 ? 8 : bit_depth_from_data(stack.frames);
  }
  return stack;
}

FocalStack load_stack_unit_grey(const fs::path& path, int min_frames) {
  require_input(path);
  fs::path tiff, meta_path;
  if (fs::is_directory(path) && fs::exists(path / "frames.tif")) {
    tiff = path / "frames.tif";
    if (fs::exists(path / "meta.json")) meta_path = path / "meta.json";
  } else if (!fs::is_directory(path) && is_tiff(path)) {
    tiff = path;
    if (fs::exists(path.parent_path() / "meta.json")) meta_path = path.parent_path() / "meta.json";
  }
  if (tiff.empty()) {  // a folder of single images
    FocalStack stack = load_stack(path, min_frames);
    for (auto& f : stack.frames) f = to_unit_grey(f, stack.bit_depth);
    return stack;
  }
  FocalStack stack;
  stack.source = path;
  // meta.json first: its bit depth gives each page's scale as the page is read. Without one, the
  // pages are kept as stored values and scaled once the stack's largest value is known.
  if (!meta_path.empty()) {
    stack.meta_path = meta_path;
    stack.meta = read_meta_object(meta_path);
  }
  const int meta_bits = bit_depth_from_meta(stack.meta);
  cv::Size first_size;  // the first page's, which every page must match
  int first_type = -1;
  int container_bits = 8;
  double max_value = 0.0;
  try {
    imageio::read_tiff_pages(tiff, [&](std::size_t i, cv::Mat& page) {
      const std::string name = tiff.string() + " page " + std::to_string(i);
      check_frame(page, name);
      if (page.channels() == 4) cv::cvtColor(page, page, cv::COLOR_BGRA2BGR);
      if (i == 0) {
        first_size = page.size();
        first_type = page.type();
        container_bits = page.depth() == CV_8U ? 8 : 16;
        if (meta_bits != 0) check_meta_bits(meta_bits, container_bits, meta_path);
        stack.colour = page.channels() == 3;
      } else if (page.size() != first_size || page.type() != first_type) {
        throw PipelineError(name,
                            mismatch_text(name, page, tiff.string() + " page 0", first_size, first_type));
      }
      const int bits = meta_bits != 0 ? meta_bits : container_bits == 8 ? 8 : 0;
      if (bits == 0) {
        double mx = 0.0;
        cv::minMaxLoc(page.reshape(1), nullptr, &mx);
        max_value = std::max(max_value, mx);
      }
      cv::Mat grey;
      convert_grey(page, bits != 0 ? 1.0 / (std::ldexp(1.0, bits) - 1.0) : 1.0, grey);
      page.release();  // its buffer serves the next page
      stack.frames.push_back(std::move(grey));
    });
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError(tiff.string(), e.what());
  }
  if (stack.size() < min_frames)
    throw PipelineError("input", path.string() + ": a stack needs at least " + std::to_string(min_frames) +
                                     " frames, found " + std::to_string(stack.size()));
  stack.focus_distance_m = focus_distances_from_meta(stack.meta, stack.size(), meta_path.string());
  if (meta_bits != 0) {
    stack.bit_depth = meta_bits;
  } else if (container_bits == 8) {
    stack.bit_depth = 8;
  } else {
    stack.bit_depth = bits_for(max_value);
    const double scale = 1.0 / (std::ldexp(1.0, stack.bit_depth) - 1.0);
    for (auto& f : stack.frames) f.convertTo(f, CV_32F, scale);
  }
  return stack;
}

FocalStack load_session_meta(const fs::path& session_dir, int frame_count) {
  const fs::path meta_path = session_dir / "meta.json";
  if (!fs::exists(meta_path)) throw PipelineError(meta_path.string(), meta_path.string() + " is missing");
  return session_meta_from(read_json_file(meta_path), meta_path, frame_count);
}

FocalStack session_meta_from(const nlohmann::json& meta, const fs::path& meta_path, int frame_count) {
  FocalStack stack;
  stack.source = meta_path.parent_path();  // the session folder
  stack.meta_path = meta_path;
  stack.meta = meta;
  if (!stack.meta.is_object())
    throw PipelineError(stack.meta_path.string(), stack.meta_path.string() + " must hold a JSON object");
  stack.focus_distance_m = focus_distances_from_meta(stack.meta, frame_count, stack.meta_path.string());
  stack.bit_depth = bit_depth_from_meta(stack.meta);
  return stack;
}

void to_unit_grey(const cv::Mat& frame, int bit_depth, cv::Mat& out) {
  convert_grey(frame, frame.depth() == CV_32F ? 1.0 : 1.0 / (std::ldexp(1.0, bit_depth) - 1.0), out);
}

cv::Mat to_unit_grey(const cv::Mat& frame, int bit_depth) {
  cv::Mat out;
  to_unit_grey(frame, bit_depth, out);
  return out;
}

}  // namespace psfcam::pipeline
