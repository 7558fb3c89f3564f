// Calibrated confidence (confidence_calibration.hpp). The tables between the markers are written by
// eval/calibrate.py; edit the script, not the numbers.
#include "psfcam/pipeline/confidence_calibration.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <mutex>
#include <opencv2/core.hpp>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {
namespace {

// BEGIN CALIBRATION TABLES (eval/calibrate.py)
// clang-format off
const ConfidenceCalibration kTables[] = {
    {"coded_pair", "in_range",
     {0.3066f, 0.8111f, 0.9232f, 0.9638f, 0.9701f, 0.9706f, 0.9738f, 0.9856f, 0.9934f, 0.9945f, 0.9950f,
      0.9955f, 0.9960f, 0.9965f, 0.9970f, 0.9975f, 0.9980f, 0.9985f, 0.9990f, 0.9995f, 1.0000f},
     "simulator: 19 runs", 3210240, 0.4123, 0.0059, 0.0542, 0.7749, 0.8838},
    {"diffusion_pair", "in_range",
     {0.1623f, 0.1628f, 0.1633f, 0.1638f, 0.1693f, 0.1990f, 0.2679f, 0.3139f, 0.3915f, 0.4810f, 0.4992f,
      0.5088f, 0.5314f, 0.5319f, 0.5602f, 0.5706f, 0.6160f, 0.6165f, 0.6170f, 0.6175f, 0.6180f},
     "simulator: 14 runs", 811669, 0.0437, 0.0032, 0.0688, 0.9033, 0.6588},
    {"sweep", "in_range",
     {0.6104f, 0.7334f, 0.8086f, 0.8091f, 0.8096f, 0.8101f, 0.8106f, 0.8111f, 0.8116f, 0.8121f, 0.8126f,
      0.8131f, 0.8136f, 0.8141f, 0.8573f, 0.8578f, 0.8583f, 0.8588f, 0.8593f, 0.9332f, 0.9848f},
     "simulator: 27 runs", 4541465, 0.0356, 0.0009, 0.0455, 0.9685, 0.9382},
    {"sweep", "out_of_range",
     {0.1455f, 0.1663f, 0.1821f, 0.2257f, 0.3050f, 0.4954f, 0.6771f, 0.8679f, 0.9343f, 0.9899f, 0.9916f,
      0.9932f, 0.9949f, 0.9965f, 0.9970f, 0.9975f, 0.9980f, 0.9985f, 0.9990f, 0.9995f, 1.0000f},
     "simulator: 5 runs", 844800, 0.1649, 0.0079, -1.0000, -1.0000, -1.0000},
    {"sweep", "sparse",
     {0.2963f, 0.2968f, 0.2973f, 0.2978f, 0.4475f, 0.4480f, 0.4485f, 0.6249f, 0.6254f, 0.6259f, 0.6264f,
      0.6269f, 0.6274f, 0.6279f, 0.6284f, 0.6289f, 0.6294f, 0.6299f, 0.6304f, 0.6309f, 0.6314f},
     "simulator: 10 runs", 1680696, 0.2804, 0.0144, -1.0000, -1.0000, -1.0000},
};
// clang-format on
// END CALIBRATION TABLES

}  // namespace

const ConfidenceCalibration& confidence_calibration(const std::string& mode, const std::string& regime) {
  const ConfidenceCalibration* in_range = nullptr;
  for (const auto& t : kTables) {
    if (mode != t.mode) continue;
    if (regime == t.regime) return t;
    if (std::string(t.regime) == "in_range") in_range = &t;
  }
  if (in_range != nullptr) return *in_range;
  throw PipelineError("mode", "no confidence calibration for mode \"" + mode + "\"");
}

void add_confidence_rule(Regime& regime, const ConfidenceSummary& summary) {
  const double share = summary.share_at_least_half();
  regime.measured["share_confidence_at_least_half"] = share;
  if (share < 0.5) {
    char text[160];
    std::snprintf(
        text, sizeof text,
        "only %.0f %% of the known pixels are more likely right than wrong (calibrated confidence >= 0.5)",
        100.0 * share);
    regime.reasons.emplace_back(text);
  }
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

ConfidenceSummary calibrate_confidence(cv::Mat& confidence, const ConfidenceCalibration& table,
                                       const cv::Mat& known) {
  ConfidenceSummary total;
  if (confidence.empty()) return total;
  if (confidence.type() != CV_32FC1) throw PipelineError("confidence", "expected a CV_32F confidence map");
  if (!known.empty() && (known.type() != CV_8UC1 || known.size() != confidence.size()))
    throw PipelineError("confidence", "the known-pixel mask must be CV_8U of the map's size");
  std::mutex m;
  cv::parallel_for_(cv::Range(0, confidence.rows), [&](const cv::Range& range) {
    ConfidenceSummary part;
    for (int y = range.start; y < range.end; ++y) {
      float* c = confidence.ptr<float>(y);
      const unsigned char* k = known.empty() ? nullptr : known.ptr<unsigned char>(y);
      for (int x = 0; x < confidence.cols; ++x) {
        c[x] = calibrated(table, c[x]);
        if (std::isnan(c[x]) || (k != nullptr && k[x] == 0)) continue;
        ++part.known;
        part.at_least_half += c[x] >= 0.5f ? 1 : 0;
        part.sum += c[x];
      }
    }
    std::lock_guard lock(m);
    total.known += part.known;
    total.at_least_half += part.at_least_half;
    total.sum += part.sum;
  });
  return total;
}

nlohmann::json calibration_report(const ConfidenceSummary& summary, const ConfidenceCalibration& table) {
  return {{"calibrated", true},
          {"table", std::string(table.mode) + "/" + table.regime},
          {"meaning", "probability that the pixel is right, measured on the fit's pixels"},
          {"fitted_on", table.fitted_on},
          {"fit_pixels", table.pixels},
          {"fit_ece_raw", table.ece_raw},
          {"fit_ece", table.ece},
          {"share_at_least_half", summary.share_at_least_half()},
          // The share of the known pixels the run expects to be right.
          {"mean_confidence", summary.mean()},
          {"suite",
           table.suite_ece < 0.0
               ? nlohmann::json("not checked")
               : nlohmann::json{{"ece", table.suite_ece},
                                {"share_at_least_half", table.suite_share_at_least_half},
                                {"right_at_least_half", table.suite_right_at_least_half},
                                {"source", "make eval on the independent suite, every scene's pixels"}}}};
}

}  // namespace psfcam::pipeline
