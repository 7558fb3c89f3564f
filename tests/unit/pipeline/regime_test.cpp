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
  std::string name, mode, scene, rig;
  nlohmann::json params;
  nlohmann::json broken;                          // the scene settings at the map's break point
  nlohmann::json sim = nlohmann::json::object();  // the scene's own settings
};

void PrintTo(const RegimeCase& c, std::ostream* os) { *os << c.name; }

struct Outcome {
  nlohmann::json regime;
  double mean_confidence = 0.0;
};

Outcome run_at(const RegimeCase& c, const nlohmann::json& setting, const std::string& tag,
               const fs::path& tmp) {
  const fs::path session = tmp / ("session-" + tag);
  nlohmann::json scene = {
      {"width", 160}, {"height", 128}, {"seed", 9}, {"texture", "strong"}, {"contrast", 1.0}};
  scene.update(c.sim);
  scene.update(setting);
  sim::simulate_session(c.scene, c.mode, sim::load_rig(c.rig), scene, session);
  RunContext ctx;
  ctx.session_dir = session;
  ctx.out_dir = tmp / ("out-" + tag);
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
      fs::temp_directory_path() / ("psfcam_regime_" + c.name + "_" + std::to_string(::getpid()));
  fs::remove_all(tmp);
  const Outcome full = run_at(c, nlohmann::json::object(), "full", tmp);
  const Outcome broken = run_at(c, c.broken, "broken", tmp);
  std::printf("%s: as rendered %s (mean confidence %.3f); at %s %s (mean confidence %.3f) %s\n",
              c.name.c_str(), full.regime.value("state", "?").c_str(), full.mean_confidence,
              c.broken.dump().c_str(), broken.regime.value("state", "?").c_str(), broken.mean_confidence,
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

// The staircase at 0.8–0.92 m gives the coded pair 0–22 px of blur.
const nlohmann::json kNearStairs = {{"near_m", 0.8}, {"far_m", 0.92}};

INSTANTIATE_TEST_SUITE_P(
    BreakPoints, Regimes,
    ::testing::Values(RegimeCase{"sweep_contrast",
                                 "sweep",
                                 "staircase",
                                 "sim-voicecoil",
                                 nlohmann::json::object(),
                                 {{"contrast", 0.005}}},
                      RegimeCase{"coded_pair_contrast",
                                 "coded_pair",
                                 "staircase",
                                 "sim-lcos",
                                 {{"blur_range", "-1:23"}},
                                 {{"contrast", 0.03}},
                                 kNearStairs},
                      // Noise far above the rig's σ (0.0036): taken at its measured σ, the pair says it is
                      // unsure rather than settling on a small blur with confidence 0.82.
                      RegimeCase{"coded_pair_noise",
                                 "coded_pair",
                                 "staircase",
                                 "sim-lcos",
                                 {{"blur_range", "-1:23"}},
                                 {{"noise", "calibrated"}, {"noise_sigma", 0.03}},
                                 kNearStairs},
                      RegimeCase{"diffusion_contrast",
                                 "diffusion_pair",
                                 "cards",
                                 "sim-lcos",
                                 nlohmann::json::object(),
                                 {{"contrast", 0.01}}}),
    [](const ::testing::TestParamInfo<RegimeCase>& info) { return info.param.name; });

}  // namespace
}  // namespace psfcam::pipeline
