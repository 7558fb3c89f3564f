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
     {0.3374f, 0.9065f, 0.9427f, 0.9504f, 0.9678f, 0.9783f, 0.9814f, 0.9819f, 0.9824f, 0.9829f, 0.9834f,
      0.9839f, 0.9844f, 0.9849f, 0.9854f, 0.9877f, 0.9979f, 0.9985f, 0.9990f, 0.9995f, 1.0000f},
     "simulator: 26 runs", 4392960, 0.4946, 0.0400, 0.0214, 0.6815, 0.9310},
    {"diffusion_pair", "in_range",
     {0.2270f, 0.2275f, 0.3073f, 0.3078f, 0.3083f, 0.3088f, 0.3093f, 0.3115f, 0.3339f, 0.3634f, 0.3986f,
      0.5335f, 0.6619f, 0.6891f, 0.6896f, 0.6901f, 0.6906f, 0.6911f, 0.6916f, 0.6921f, 0.6926f},
     "simulator: 10 runs", 1517082, 0.0693, 0.0010, 0.0487, 0.8884, 0.6584},
    {"sweep", "in_range",
     {0.6105f, 0.7348f, 0.8084f, 0.8089f, 0.8094f, 0.8099f, 0.8104f, 0.8109f, 0.8114f, 0.8119f, 0.8124f,
      0.8129f, 0.8134f, 0.8139f, 0.8578f, 0.8583f, 0.8588f, 0.8593f, 0.8598f, 0.9336f, 0.9848f},
     "simulator: 27 runs", 4541465, 0.0356, 0.0009, 0.0459, 0.9669, 0.9385},
    {"sweep", "out_of_range",
     {0.1454f, 0.1658f, 0.1820f, 0.2248f, 0.3042f, 0.4945f, 0.6771f, 0.8678f, 0.9343f, 0.9899f, 0.9916f,
      0.9932f, 0.9949f, 0.9965f, 0.9970f, 0.9975f, 0.9980f, 0.9985f, 0.9990f, 0.9995f, 1.0000f},
     "simulator: 5 runs", 844800, 0.1643, 0.0079, -1.0000, -1.0000, -1.0000},
    {"sweep", "sparse",
     {0.3059f, 0.3064f, 0.3069f, 0.3074f, 0.4400f, 0.4405f, 0.4410f, 0.5638f, 0.6258f, 0.6263f, 0.6268f,
      0.6273f, 0.6278f, 0.6283f, 0.6288f, 0.6293f, 0.6298f, 0.6303f, 0.6308f, 0.6313f, 0.6318f},
     "simulator: 10 runs", 1680696, 0.2737, 0.0080, -1.0000, -1.0000, -1.0000},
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
