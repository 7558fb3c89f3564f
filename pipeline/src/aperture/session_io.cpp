#include "psfcam/pipeline/coded/session_io.hpp"

#include <cmath>
#include <fstream>
#include <limits>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/optics/aperture.hpp"
#include "psfcam/optics/thin_lens.hpp"
#include "psfcam/pipeline/coded/aperture_jobs.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::coded {

CodedSession load_coded_session(const std::filesystem::path& dir) {
  CodedSession s;
  const auto meta_path = dir / "meta.json";
  std::ifstream in(meta_path);
  if (!in) throw PipelineError("meta.json", "no meta.json in " + dir.string());
  try {
    in >> s.meta;
  } catch (const std::exception& e) {
    throw PipelineError("meta.json", std::string("not valid JSON: ") + e.what());
  }
  std::vector<cv::Mat> pages;
  try {
    pages = imageio::read_tiff(dir / "frames.tif");
  } catch (const std::exception& e) {
    throw PipelineError("frames.tif", e.what());
  }
  if (pages.empty()) throw PipelineError("frames.tif", "holds no frames");
  int bits = 16;
  if (s.meta.contains("rig") && s.meta["rig"].contains("optics") &&
      s.meta["rig"]["optics"].contains("bit_depth"))
    bits = s.meta["rig"]["optics"]["bit_depth"].get<int>();
  // The device that showed the patterns: an LCoS passes fill·t and leaks 1/contrast when closed.
  LightModel light;
  if (s.meta.contains("rig") && s.meta["rig"].contains("devices") &&
      s.meta["rig"]["devices"].contains("aperture")) {
    const auto& ap = s.meta["rig"]["devices"]["aperture"];
    light.fill_factor = ap.value("fill_factor", 1.0);
    light.contrast = ap.value("contrast", 0.0);
  }
  s.light_model = {{"fill_factor", light.fill_factor},
                   {"contrast", light.contrast},
                   {"device", light.contrast > 0 ? "lcos" : "photomask"}};
  const nlohmann::json frames = s.meta.value("frames", nlohmann::json::array());
  const nlohmann::json apertures = s.meta.value("apertures", nlohmann::json::object());
  for (std::size_t i = 0; i < pages.size(); ++i) {
    CodedFrame f;
    const double scale = pages[i].depth() == CV_16U  ? 1.0 / ((1 << bits) - 1)
                         : pages[i].depth() == CV_8U ? 1.0 / 255.0
                                                     : 1.0;
    pages[i].convertTo(f.image, CV_32FC1, scale);
    if (f.image.channels() != 1) throw PipelineError("frames.tif", "expected grey frames");
    if (i < frames.size()) {
      const auto& fm = frames[i];
      if (fm.contains("aperture_pattern") && fm["aperture_pattern"].is_string())
        f.pattern_id = fm["aperture_pattern"].get<std::string>();
      f.gain_db = fm.value("gain_db", 0.0);
      if (fm.contains("focus_distance_m") && fm["focus_distance_m"].is_number())
        f.focus_distance_m = fm["focus_distance_m"].get<double>();
    }
    if (!f.pattern_id.empty()) {
      const std::string field = "meta.json: apertures." + f.pattern_id;
      if (!apertures.contains(f.pattern_id) || !apertures[f.pattern_id].contains("pattern"))
        throw PipelineError(field, "frame " + std::to_string(i) + " names a pattern meta.json does not hold");
      const auto& rows = apertures[f.pattern_id]["pattern"];
      if (!rows.is_array() || rows.empty())
        throw PipelineError(field + ".pattern", "expected rows of numbers");
      const int n = static_cast<int>(rows.size());
      cv::Mat t(n, n, CV_32FC1);
      for (int y = 0; y < n; ++y) {
        if (!rows[y].is_array() || static_cast<int>(rows[y].size()) != n)
          throw PipelineError(field + ".pattern", "expected a square pattern");
        for (int x = 0; x < n; ++x) t.at<float>(y, x) = rows[y][x].get<float>();
      }
      try {
        optics::validate_transmittance(t, field);
      } catch (const optics::ApertureError& e) {
        throw PipelineError(field, e.what());
      }
      f.transmittance = effective_transmittance(t, light);
    }
    s.frames.push_back(std::move(f));
  }
  return s;
}

std::pair<double, double> parse_range(const nlohmann::json& v, const std::string& field) {
  double lo = 0, hi = 0;
  if (v.is_string()) {
    const std::string s = v.get<std::string>();
    const auto colon = s.find(':', 1);
    if (colon == std::string::npos) throw PipelineError(field, "expected MIN:MAX, got '" + s + "'");
    try {
      lo = std::stod(s.substr(0, colon));
      hi = std::stod(s.substr(colon + 1));
    } catch (const std::exception&) {
      throw PipelineError(field, "expected MIN:MAX numbers, got '" + s + "'");
    }
  } else if (v.is_array() && v.size() == 2 && v[0].is_number() && v[1].is_number()) {
    lo = v[0].get<double>();
    hi = v[1].get<double>();
  } else {
    throw PipelineError(field, "expected \"MIN:MAX\" or [min, max]");
  }
  if (!(hi >= lo) || !std::isfinite(lo) || !std::isfinite(hi))
    throw PipelineError(field, "expected MIN <= MAX");
  if (std::max(std::abs(lo), std::abs(hi)) > 200)
    throw PipelineError(field, "blur sizes beyond 200 px are not supported");
  return {lo, hi};
}

double frame_sigma(const nlohmann::json& params, const nlohmann::json& meta, double gain_db,
                   std::string* source) {
  if (params.contains("sigma") && !params["sigma"].is_null()) {
    if (!params["sigma"].is_number() || !(params["sigma"].get<double>() > 0))
      throw PipelineError("params.sigma", "expected a noise std > 0 (image range 0..1)");
    if (source) *source = "params.sigma";
    return params["sigma"].get<double>();
  }
  if (meta.contains("rig") && meta["rig"].contains("sensor") &&
      meta["rig"]["sensor"].contains("noise_calibration")) {
    if (source) *source = "rig sensor.noise_calibration at " + std::to_string(gain_db) + " dB";
    return sigma_from_gain(meta["rig"]["sensor"]["noise_calibration"], gain_db);
  }
  if (source) *source = "default 0.005";
  return 0.005;
}

double depth_from_blur_m(double blur_px, double f_mm, double n, double pitch_um, double focus_m) {
  const double a_mm = f_mm / n;
  const double s_mm = optics::lens_sensor_for_focus_mm(f_mm, focus_m);
  // b·pitch = A(s − v)/v  ⇒  v = A·s / (b·pitch + A)
  const double b_mm = blur_px * pitch_um * 1e-3;
  if (b_mm + a_mm <= 0) return std::numeric_limits<double>::quiet_NaN();
  const double v = a_mm * s_mm / (b_mm + a_mm);
  const double inv_z = 1.0 / f_mm - 1.0 / v;  // 1/mm
  if (inv_z <= 0) return std::numeric_limits<double>::infinity();
  return 1e-3 / inv_z;
}

void write_float_tiff(const std::filesystem::path& path, const cv::Mat& image) {
  cv::Mat f;
  image.convertTo(f, CV_32FC1);
  imageio::write_tiff(path, f);
}

void write_report(const std::filesystem::path& path, const nlohmann::json& report) {
  imageio::atomic_write(path, report.dump(2) + "\n");
}

}  // namespace psfcam::pipeline::coded
