// The regime each calibrated mode declares (report.json "regime"), at the break points the breakdown
// maps found (docs/results/breakdown/): at texture contrast ≈ 1 % (sweep) and 3 % (coded pair,
// diffusion) each method has broken. There it must say so: the report is out_of_range with a reason, and the
// mean calibrated confidence is below one half (no confident wrong answer over the image). At full contrast
// the same scene is in range.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <string>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::pipeline {
namespace {

namespace fs = std::filesystem;

struct RegimeCase {
  std::string mode, scene, rig;
  nlohmann::json params;
  double broken_contrast;                         // the map's break point (or beyond it)
  nlohmann::json sim = nlohmann::json::object();  // the scene's own settings
};

void PrintTo(const RegimeCase& c, std::ostream* os) { *os << c.mode; }

struct Outcome {
  nlohmann::json regime;
  double mean_confidence = 0.0;
};

Outcome run_at(const RegimeCase& c, double contrast, const fs::path& tmp) {
  const fs::path session = tmp / ("session-" + std::to_string(contrast));
  nlohmann::json scene = {
      {"width", 160}, {"height", 128}, {"seed", 9}, {"texture", "strong"}, {"contrast", contrast}};
  scene.update(c.sim);
  sim::simulate_session(c.scene, c.mode, sim::load_rig(c.rig), scene, session);
  RunContext ctx;
  ctx.session_dir = session;
  ctx.out_dir = tmp / ("out-" + std::to_string(contrast));
  ctx.params = c.params;
  const nlohmann::json report = run_session(c.mode, ctx);
  const cv::Mat conf = imageio::read_tiff(ctx.out_dir / "confidence.tif").at(0);
  double sum = 0.0;
  int n = 0;
  for (int y = 0; y < conf.rows; ++y)
    for (int x = 0; x < conf.cols; ++x)
      if (std::isfinite(conf.at<float>(y, x))) {
        sum += conf.at<float>(y, x);
        ++n;
      }
  return {report.value("regime", nlohmann::json()), n > 0 ? sum / n : 0.0};
}

class Regimes : public ::testing::TestWithParam<RegimeCase> {};

TEST_P(Regimes, OutOfRangeIsDeclaredWithLowConfidenceAtTheBreakPoint) {
  const RegimeCase& c = GetParam();
  const fs::path tmp =
      fs::temp_directory_path() / ("psfcam_regime_" + c.mode + "_" + std::to_string(::getpid()));
  fs::remove_all(tmp);
  const Outcome full = run_at(c, 1.0, tmp);
  const Outcome broken = run_at(c, c.broken_contrast, tmp);
  std::printf("%s: full contrast %s (mean confidence %.3f); contrast %g %s (mean confidence %.3f) %s\n",
              c.mode.c_str(), full.regime.value("state", "?").c_str(), full.mean_confidence,
              c.broken_contrast, broken.regime.value("state", "?").c_str(), broken.mean_confidence,
              broken.regime.dump().c_str());
  ASSERT_TRUE(full.regime.is_object()) << c.mode << ": no regime in the report";
  EXPECT_EQ(full.regime["state"], "in_range") << full.regime.dump();
  EXPECT_GT(full.mean_confidence, 0.5);
  ASSERT_TRUE(broken.regime.is_object());
  EXPECT_EQ(broken.regime["state"], "out_of_range") << broken.regime.dump();
  EXPECT_FALSE(broken.regime["reasons"].empty());
  EXPECT_LT(broken.mean_confidence, 0.5);
  fs::remove_all(tmp);
}

INSTANTIATE_TEST_SUITE_P(
    Modes, Regimes,
    ::testing::Values(RegimeCase{"sweep", "staircase", "sim-voicecoil", nlohmann::json::object(), 0.005},
                      // the staircase 0.8–0.92 m: blur 0–22 px
                      RegimeCase{"coded_pair",
                                 "staircase",
                                 "sim-lcos",
                                 {{"blur_range", "-1:23"}},
                                 0.03,
                                 {{"near_m", 0.8}, {"far_m", 0.92}}},
                      RegimeCase{"diffusion_pair", "cards", "sim-lcos", nlohmann::json::object(), 0.01}),
    [](const ::testing::TestParamInfo<RegimeCase>& info) { return info.param.mode; });

}  // namespace
}  // namespace psfcam::pipeline
