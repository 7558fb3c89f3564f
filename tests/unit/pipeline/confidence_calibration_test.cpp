// Calibrated confidence: each mode's table is a fitted, monotone map into [0, 1]; the map is
// piecewise linear through its knots; and a default run of every calibrated mode returns the map of
// the raw score it returns with calibrate_confidence=false, saying so in its report.
#include "psfcam/pipeline/confidence_calibration.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <limits>
#include <string>

#include "every_mode_case.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/report.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::pipeline {
namespace {

namespace fs = std::filesystem;

const char* const kCalibratedModes[] = {"sweep", "coded_pair", "diffusion_pair"};

TEST(ConfidenceCalibration, EveryModesTableIsFittedMonotoneAndWithinZeroToOne) {
  for (const char* mode : kCalibratedModes) {
    const ConfidenceCalibration& t = confidence_calibration(mode);
    EXPECT_EQ(std::string(t.mode), mode);
    EXPECT_EQ(std::string(t.fitted_on).rfind("simulator", 0), 0u) << mode << ": " << t.fitted_on;
    EXPECT_GT(t.pixels, 100000) << mode;
    // The fit must have improved on the raw score on its own pixels, and the default table has been
    // checked on the independent suite (make eval), whose figures every report quotes.
    EXPECT_LT(t.ece, t.ece_raw) << mode;
    EXPECT_GE(t.suite_ece, 0.0) << mode;
    EXPECT_GT(t.suite_right_at_least_half, 0.5) << mode;
    for (int k = 0; k < kCalibrationKnots; ++k) {
      EXPECT_GE(t.knots[static_cast<std::size_t>(k)], 0.0f) << mode << " knot " << k;
      EXPECT_LE(t.knots[static_cast<std::size_t>(k)], 1.0f) << mode << " knot " << k;
      if (k > 0) {
        EXPECT_GE(t.knots[static_cast<std::size_t>(k)], t.knots[static_cast<std::size_t>(k) - 1])
            << mode << " knot " << k;
      }
    }
  }
  // The sweep maps a run out of range (no consistent index) by a table fitted on such runs; a mode
  // without one uses its in-range table.
  const ConfidenceCalibration& sweep_out = confidence_calibration("sweep", "out_of_range");
  EXPECT_EQ(std::string(sweep_out.regime), "out_of_range");
  EXPECT_GT(sweep_out.pixels, 100000);
  EXPECT_LT(sweep_out.knots.front(), 0.5f);  // a guess is not reported as likely right
  EXPECT_EQ(&confidence_calibration("coded_pair", "out_of_range"), &confidence_calibration("coded_pair"));
  try {
    confidence_calibration("coded_single");
    ADD_FAILURE() << "coded_single has no calibration";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "mode");
  }
}

TEST(ConfidenceCalibration, MapIsPiecewiseLinearThroughTheKnots) {
  ConfidenceCalibration t;
  for (int k = 0; k < kCalibrationKnots; ++k)
    t.knots[static_cast<std::size_t>(k)] = 0.2f + 0.6f * static_cast<float>(k * k) / static_cast<float>(400);
  const float step = 1.0f / static_cast<float>(kCalibrationKnots - 1);
  for (int k = 0; k < kCalibrationKnots; ++k)
    EXPECT_NEAR(calibrated(t, static_cast<float>(k) * step), t.knots[static_cast<std::size_t>(k)], 1e-6f)
        << k;
  // halfway between knots 3 and 4
  EXPECT_NEAR(calibrated(t, 3.5f * step), 0.5f * (t.knots[3] + t.knots[4]), 1e-6f);
  EXPECT_FLOAT_EQ(calibrated(t, -0.3f), t.knots.front());
  EXPECT_FLOAT_EQ(calibrated(t, 7.0f), t.knots.back());
  EXPECT_TRUE(std::isnan(calibrated(t, std::numeric_limits<float>::quiet_NaN())));
  cv::Mat m(2, 2, CV_32F, cv::Scalar(0.0f));
  m.at<float>(0, 1) = 1.0f;
  m.at<float>(1, 0) = std::numeric_limits<float>::quiet_NaN();
  const ConfidenceSummary summary = calibrate_confidence(m, t);
  EXPECT_FLOAT_EQ(m.at<float>(0, 0), t.knots.front());
  EXPECT_FLOAT_EQ(m.at<float>(0, 1), t.knots.back());
  EXPECT_TRUE(std::isnan(m.at<float>(1, 0)));
  EXPECT_EQ(summary.known, 3);  // the NaN is not counted
  const nlohmann::json r = calibration_report(summary, t);
  EXPECT_NEAR(r["share_at_least_half"].get<double>(), 1.0 / 3.0, 1e-9);  // 0.8 of three known pixels
  EXPECT_NEAR(r["mean_confidence"].get<double>(), (2.0 * t.knots.front() + t.knots.back()) / 3.0, 1e-6);
  // A mask leaves pixels out of the summary, not out of the map.
  cv::Mat n(2, 2, CV_32F, cv::Scalar(1.0f));
  cv::Mat known(2, 2, CV_8U, cv::Scalar(255));
  known.at<unsigned char>(1, 1) = 0;
  EXPECT_EQ(calibrate_confidence(n, t, known).known, 3);
  EXPECT_FLOAT_EQ(n.at<float>(1, 1), t.knots.back());
}

class CalibratedDefaults : public ::testing::TestWithParam<psfcam::testing::ModeCase> {};

// A default run returns the calibrated map of the raw score; the report says which it is.
TEST_P(CalibratedDefaults, ConfidenceIsTheMapOfTheRawScore) {
  const auto& c = GetParam();
  const fs::path tmp =
      fs::temp_directory_path() / ("psfcam_calibration_" + c.mode + "_" + std::to_string(::getpid()));
  fs::remove_all(tmp);
  sim::simulate_session(c.scene, c.mode, sim::load_rig(c.rig), {{"width", 96}, {"height", 80}, {"seed", 4}},
                        tmp / "session");
  auto run = [&](const std::string& name, bool calibrate) {
    RunContext ctx;
    ctx.session_dir = tmp / "session";
    ctx.out_dir = tmp / name;
    ctx.params = c.params;
    if (!calibrate) ctx.params["calibrate_confidence"] = false;
    const nlohmann::json report = run_session(c.mode, ctx);
    nlohmann::json stage;
    for (const auto& s : report["stages"])
      if (s["name"] == "calibrate_confidence") stage = s;
    EXPECT_FALSE(stage.is_null()) << c.mode << ": no calibrate_confidence stage";
    if (!stage.is_null()) {
      EXPECT_EQ(stage["model"]["calibrated"], calibrate) << c.mode;
    }
    return imageio::read_tiff(tmp / name / "confidence.tif").at(0);
  };
  const cv::Mat calibrated_map = run("default", true);
  const cv::Mat raw = run("raw", false);
  const ConfidenceCalibration& table = confidence_calibration(c.mode);
  ASSERT_EQ(calibrated_map.size(), raw.size());
  int differ = 0;
  for (int y = 0; y < raw.rows; ++y)
    for (int x = 0; x < raw.cols; ++x) {
      const float want = calibrated(table, raw.at<float>(y, x)), got = calibrated_map.at<float>(y, x);
      if (std::isnan(want) != std::isnan(got) || (!std::isnan(want) && std::abs(want - got) > 1e-5f))
        ++differ;
    }
  EXPECT_EQ(differ, 0) << c.mode;
  fs::remove_all(tmp);
}

std::vector<psfcam::testing::ModeCase> calibrated_cases() {
  std::vector<psfcam::testing::ModeCase> out;
  for (const auto& c : psfcam::testing::every_mode_case())
    if (c.mode != "coded_single") out.push_back(c);
  return out;
}

INSTANTIATE_TEST_SUITE_P(Modes, CalibratedDefaults, ::testing::ValuesIn(calibrated_cases()),
                         psfcam::testing::mode_case_name);

}  // namespace
}  // namespace psfcam::pipeline
