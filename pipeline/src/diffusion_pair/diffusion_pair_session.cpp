// The diffusion_pair mode on a stored session: frames.tif (two pages; meta.json frames[].diffuser_in
// says which is which), the rig profile in meta.json ("diffuser" and "optics"), results beside it.
#include <algorithm>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {
namespace diffusion {

cv::Mat to_unit_float(const cv::Mat& frame, int bit_depth) {
  cv::Mat out;
  if (frame.depth() == CV_32F || frame.depth() == CV_64F) {
    frame.convertTo(out, CV_32F);
    return out;
  }
  const int bits = std::clamp(bit_depth, 1, 16);
  frame.convertTo(out, CV_32F, 1.0 / (std::pow(2.0, bits) - 1.0));
  return out;
}

void write_diffusion_outputs(const std::filesystem::path& dir, const DiffusionPairResult& result) {
  std::error_code ec;
  std::filesystem::create_directories(dir, ec);
  if (ec) throw PipelineError("out", "cannot create " + dir.string() + ": " + ec.message());
  try {
    imageio::write_tiff(dir / "diffusion.tif", result.size_px,
                        "diffusion size r (px, eq 5.3), NaN = unknown");
    imageio::write_tiff(dir / "depth.tif", result.depth_mm, "depth behind the diffuser (mm), NaN = unknown");
    imageio::write_tiff(dir / "confidence.tif", result.confidence, "confidence 0..1");
    imageio::write_png_preview(dir / "diffusion.png", result.size_px, 0.0, 0.0, cv::COLORMAP_VIRIDIS);
    imageio::write_png_preview(dir / "depth.png", result.depth_mm, 0.0, 0.0, cv::COLORMAP_VIRIDIS);
    imageio::write_png_preview(dir / "confidence.png", result.confidence, 0.0, 1.0);
    imageio::atomic_write(dir / "report.json", result.report.dump(2) + "\n");
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError(e.path().filename().string(), e.what());
  }
}

}  // namespace diffusion

namespace {

nlohmann::json read_meta(const std::filesystem::path& path) {
  std::ifstream in(path);
  if (!in) throw PipelineError("meta.json", "cannot open " + path.string());
  try {
    return nlohmann::json::parse(in);
  } catch (const nlohmann::json::exception& e) {
    throw PipelineError("meta.json", path.string() + " is not valid JSON: " + e.what());
  }
}

int bit_depth_of(const nlohmann::json& meta, const std::vector<cv::Mat>& frames) {
  const nlohmann::json rig = meta.value("rig", nlohmann::json::object());
  for (const char* section : {"sensor", "optics"}) {
    const auto s = rig.value(section, nlohmann::json::object());
    if (s.is_object() && s.contains("bit_depth") && s.at("bit_depth").is_number_integer()) {
      return s.at("bit_depth").get<int>();
    }
  }
  if (frames.front().depth() == CV_8U) return 8;
  double hi = 0.0;
  for (const auto& f : frames) {
    double lo = 0.0;
    double m = 0.0;
    cv::minMaxLoc(f.reshape(1), &lo, &m);
    hi = std::max(hi, m);
  }
  int bits = 8;
  while (bits < 16 && hi > std::pow(2.0, bits) - 1.0) ++bits;
  return bits;
}

}  // namespace

nlohmann::json run_diffusion_pair_session(const RunContext& ctx) {
  const auto frames_path = ctx.session_dir / "frames.tif";
  const auto meta_path = ctx.session_dir / "meta.json";
  if (!std::filesystem::exists(frames_path))
    throw PipelineError("frames.tif", "missing: " + frames_path.string());
  if (!std::filesystem::exists(meta_path)) throw PipelineError("meta.json", "missing: " + meta_path.string());
  const nlohmann::json meta = read_meta(meta_path);
  std::vector<cv::Mat> frames;
  try {
    frames = imageio::read_tiff(frames_path);
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError("frames.tif", e.what());
  }
  if (frames.size() != 2) {
    throw PipelineError("frames.tif",
                        "a diffusion pair needs exactly 2 pages (got " + std::to_string(frames.size()) + ")");
  }
  if (!meta.contains("rig") || !meta.at("rig").is_object()) {
    throw PipelineError("meta.json",
                        "no rig profile (meta.json \"rig\") to read the diffuser and optics from");
  }

  // which page is which: frames[].diffuser_in; without it page 0 is the clear one
  int clear_index = 0;
  std::string order_from = "page order (no frames[].diffuser_in in meta.json)";
  const nlohmann::json mframes = meta.value("frames", nlohmann::json::array());
  if (mframes.is_array() && mframes.size() == 2 && mframes[0].contains("diffuser_in") &&
      mframes[1].contains("diffuser_in")) {
    const bool in0 = mframes[0].at("diffuser_in").get<bool>();
    const bool in1 = mframes[1].at("diffuser_in").get<bool>();
    if (in0 == in1) {
      throw PipelineError("meta.json frames[].diffuser_in",
                          "one frame must be taken with the diffuser and one without");
    }
    clear_index = in0 ? 1 : 0;
    order_from = "frames[].diffuser_in";
  } else if (mframes.is_array() && !mframes.empty() && mframes.size() != 2) {
    throw PipelineError("meta.json frames", "expected 2 frame records to match frames.tif");
  }
  double focus_mm = 0.0;
  if (mframes.is_array() && !mframes.empty()) {
    const auto& f = mframes[static_cast<std::size_t>(clear_index)];
    if (f.contains("focus_distance_m") && f.at("focus_distance_m").is_number()) {
      focus_mm = f.at("focus_distance_m").get<double>() * 1e3;
    }
  }

  const int bits = bit_depth_of(meta, frames);
  const cv::Mat clear = diffusion::to_unit_float(frames[static_cast<std::size_t>(clear_index)], bits);
  const cv::Mat diffused = diffusion::to_unit_float(frames[static_cast<std::size_t>(1 - clear_index)], bits);
  const diffusion::DiffusionPairConfig config =
      diffusion::config_from_rig(meta.at("rig"), ctx.params, clear.size(), focus_mm);
  diffusion::DiffusionPairResult result =
      diffusion::run_diffusion_pair(clear, diffused, config, ctx.progress, ctx.cancel);
  result.report["mode"] = "diffusion_pair";
  result.report["session"] = meta.value("session", std::string());
  result.report["frames"] = {{"clear_page", clear_index},
                             {"diffused_page", 1 - clear_index},
                             {"order_from", order_from},
                             {"bit_depth", bits}};
  result.report["params"] = ctx.params;
  diffusion::write_diffusion_outputs(ctx.out_dir.empty() ? ctx.session_dir : ctx.out_dir, result);
  return result.report;
}

}  // namespace psfcam::pipeline
