#pragma once
// Calibrated confidence: each mode's raw confidence score is mapped so that its value is the measured
// probability that the pixel is right (sweep: index within ±1 frame; coded pair: blur within ±1 px;
// diffusion: depth within ±0.05 mm).
//
// The map is monotone and piecewise linear through kCalibrationKnots knots at raw scores 0, 1/20,
// …, 1. It is fitted on the simulator (eval/calibrate.py: `psfcam simulate` scenes of several
// textures, shakes and seeds, processed with calibrate_confidence=false, then an isotonic fit of
// "right" against the raw score) and checked on the independent evaluation suite (`make eval`).
// The knots live in confidence_calibration.cpp, which that script rewrites.

#include <array>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace psfcam::pipeline {

inline constexpr int kCalibrationKnots = 21;

struct ConfidenceCalibration {
  const char* mode = "";    // "sweep", "coded_pair", "diffusion_pair"
  const char* regime = "";  // "in_range", or a class the mode measures ("out_of_range", "sparse")
  std::array<float, kCalibrationKnots> knots{};  // P(right) at raw score k / (kCalibrationKnots − 1)
  const char* fitted_on = "";                    // what the fit saw
  long pixels = 0;                               // pixels in the fit
  double ece_raw = 0.0;  // expected calibration error of the raw score on the fit's pixels
  double ece = 0.0;      // … and of the calibrated one
  // Checked on the independent suite (`make eval`, every scene's pixels pooled; −1 = not checked):
  double suite_ece = -1.0;                  // expected calibration error
  double suite_share_at_least_half = -1.0;  // share of pixels at or above 0.5
  double suite_right_at_least_half = -1.0;  // share of those that are right
};

// The table of `mode` in `regime`; a mode with no table of its own for a regime uses its in_range
// table. A PipelineError("mode") when the mode has none.
const ConfidenceCalibration& confidence_calibration(const std::string& mode,
                                                    const std::string& regime = "in_range");

// Where a run stands against the conditions its method was measured to work in (report.json's
// "regime"): "in_range", or "out_of_range" with the measured reasons. Every calibrated mode declares
// it out of range when fewer than half of its known pixels have a calibrated confidence >= 0.5
// (the result is more likely wrong than right), besides its own measured criteria.
struct Regime {
  std::vector<std::string> reasons;  // empty: in range
  nlohmann::json measured = nlohmann::json::object();

  bool out_of_range() const { return !reasons.empty(); }
  const char* state() const { return out_of_range() ? "out_of_range" : "in_range"; }
  nlohmann::json to_json() const {
    return {{"state", state()}, {"reasons", reasons}, {"measured", measured}};
  }
};

// What one pass over a calibrated map measures: the pixels counted (known ones: not NaN and, where
// a mask is given, inside it), those at or above 0.5, and the sum of their values.
struct ConfidenceSummary {
  long known = 0, at_least_half = 0;
  double sum = 0.0;

  double share_at_least_half() const { return known > 0 ? static_cast<double>(at_least_half) / known : 0.0; }
  double mean() const { return known > 0 ? sum / static_cast<double>(known) : 0.0; }
};

// Adds the common rule to `regime` (share of known pixels >= 0.5 below one half).
void add_confidence_rule(Regime& regime, const ConfidenceSummary& summary);

// The calibrated value of one raw score (clamped to [0, 1] first; NaN stays NaN).
float calibrated(const ConfidenceCalibration& table, float raw);

// Maps every pixel of a CV_32F confidence map in place, and summarises the calibrated values in the
// same pass, over the pixels where `known` (CV_8U, optional) is non-zero.
ConfidenceSummary calibrate_confidence(cv::Mat& confidence, const ConfidenceCalibration& table,
                                       const cv::Mat& known = cv::Mat());

// The report's entry: the map's provenance and, for this run, the share of pixels at or above 0.5
// (the calibrated map says those are more likely right than wrong) and the mean.
nlohmann::json calibration_report(const ConfidenceSummary& summary, const ConfidenceCalibration& table);

}  // namespace psfcam::pipeline
