// Calibrated confidence (confidence_calibration.hpp). The tables between the markers are written by
// eval/calibrate.py; edit the script, not the numbers.
#include "psfcam/pipeline/confidence_calibration.hpp"

#include <algorithm>
#include <cmath>
#include <opencv2/core.hpp>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {
namespace {

// BEGIN CALIBRATION TABLES (eval/calibrate.py)
// clang-format off
const ConfidenceCalibration kTables[] = {
    {"sweep",
     {0.5435f, 0.5440f, 0.5445f, 0.5450f, 0.5455f, 0.5460f, 0.5465f, 0.5470f, 0.6261f, 0.6550f, 0.6555f,
      0.6560f, 0.6565f, 0.6570f, 0.8490f, 0.8495f, 0.8500f, 0.8505f, 0.8510f, 0.9257f, 0.9689f},
     "simulator: 30 scenes (balls, highlights, staircase, tilted_plane, wall)", 5039441, 0.0901, 0.0014},
    {"coded_pair",
     {0.4043f, 0.8111f, 0.9232f, 0.9638f, 0.9701f, 0.9706f, 0.9738f, 0.9856f, 0.9934f, 0.9945f, 0.9950f,
      0.9955f, 0.9960f, 0.9965f, 0.9970f, 0.9975f, 0.9980f, 0.9985f, 0.9990f, 0.9995f, 1.0000f},
     "simulator: 15 scenes (highlights, plane, staircase, tilted_plane, wall)", 2534400, 0.5083, 0.0073},
    {"diffusion_pair",
     {0.0850f, 0.0855f, 0.1007f, 0.1416f, 0.1693f, 0.1990f, 0.2679f, 0.3139f, 0.3915f, 0.4810f, 0.4992f,
      0.5088f, 0.5314f, 0.5319f, 0.5602f, 0.5706f, 0.6160f, 0.6165f, 0.6170f, 0.6175f, 0.6180f},
     "simulator: 12 scenes (cards, relief)", 760252, 0.0327, 0.0035},
};
// clang-format on
// END CALIBRATION TABLES

}  // namespace

const ConfidenceCalibration& confidence_calibration(const std::string& mode) {
  for (const auto& t : kTables)
    if (mode == t.mode) return t;
  throw PipelineError("mode", "no confidence calibration for mode \"" + mode + "\"");
}

float calibrated(const ConfidenceCalibration& table, float raw) {
  if (std::isnan(raw)) return raw;
  const float steps = static_cast<float>(kCalibrationKnots - 1);
  const float u = std::clamp(raw, 0.0f, 1.0f) * steps;
  const int k = std::min(static_cast<int>(u), kCalibrationKnots - 2);
  const float w = u - static_cast<float>(k);
  const auto& v = table.knots;
  return v[static_cast<std::size_t>(k)] +
         w * (v[static_cast<std::size_t>(k) + 1] - v[static_cast<std::size_t>(k)]);
}

void calibrate_confidence(cv::Mat& confidence, const ConfidenceCalibration& table) {
  if (confidence.empty()) return;
  if (confidence.type() != CV_32FC1) throw PipelineError("confidence", "expected a CV_32F confidence map");
  cv::parallel_for_(cv::Range(0, confidence.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      float* c = confidence.ptr<float>(y);
      for (int x = 0; x < confidence.cols; ++x) c[x] = calibrated(table, c[x]);
    }
  });
}

nlohmann::json calibration_report(const cv::Mat& calibrated_confidence, const ConfidenceCalibration& table) {
  long known = 0, at_least_half = 0;
  for (int y = 0; y < calibrated_confidence.rows; ++y) {
    const float* c = calibrated_confidence.ptr<float>(y);
    for (int x = 0; x < calibrated_confidence.cols; ++x) {
      if (std::isnan(c[x])) continue;
      ++known;
      at_least_half += c[x] >= 0.5f ? 1 : 0;
    }
  }
  return {{"calibrated", true},
          {"meaning", "probability that the pixel is right, measured on the fit's pixels"},
          {"fitted_on", table.fitted_on},
          {"fit_pixels", table.pixels},
          {"fit_ece_raw", table.ece_raw},
          {"fit_ece", table.ece},
          {"share_at_least_half",
           known > 0 ? static_cast<double>(at_least_half) / static_cast<double>(known) : 0.0}};
}

}  // namespace psfcam::pipeline
