#pragma once
// Reading coded-aperture sessions (docs/session-format.md) and the parameters both coded runners
// share. Every error is a PipelineError naming the file or field.

#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

namespace psfcam::pipeline::coded {

struct CodedFrame {
  cv::Mat image;           // CV_32FC1, 0..1 of the sensor's range
  std::string pattern_id;  // frames[].aperture_pattern
  cv::Mat transmittance;   // the pattern as the PSF sees it (LCoS fill/contrast applied)
  double gain_db = 0.0;
  std::optional<double> focus_distance_m;
};

struct CodedSession {
  nlohmann::json meta;
  std::vector<CodedFrame> frames;
  nlohmann::json light_model;  // what was applied to the patterns
};

// Frames → float by the rig's bit depth (optics.bit_depth, default 16).
CodedSession load_coded_session(const std::filesystem::path& dir);

// "MIN:MAX" or [min, max] → (min, max); throws PipelineError(field).
std::pair<double, double> parse_range(const nlohmann::json& value, const std::string& field);

// σ of a frame: params.sigma when given, else the rig's sensor.noise_calibration at the frame's
// gain, else 0.005 (reported as "default").
double frame_sigma(const nlohmann::json& params, const nlohmann::json& meta, double gain_db,
                   std::string* source);

// Object distance (m) whose signed blur is blur_px with the lens focused at focus_m (inverse of
// optics::blur_diameter_px). NaN when the blur is not reachable.
double depth_from_blur_m(double blur_px, double focal_length_mm, double f_number, double pixel_pitch_um,
                         double focus_m);

void write_float_tiff(const std::filesystem::path& path, const cv::Mat& image);
void write_report(const std::filesystem::path& path, const nlohmann::json& report);

}  // namespace psfcam::pipeline::coded
