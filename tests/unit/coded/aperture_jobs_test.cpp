#include "psfcam/pipeline/coded/aperture_jobs.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "psfcam/pipeline/session_runner.hpp"

using namespace psfcam::pipeline;

namespace {
const nlohmann::json kTable = nlohmann::json::parse(R"([
  {"gain_db": 0, "sigma": 0.001}, {"gain_db": 6, "sigma": 0.002}, {"gain_db": 12, "sigma": 0.005}])");
}

TEST(SigmaFromGain, InterpolatesLogSigmaLinearlyInDecibels) {
  EXPECT_NEAR(sigma_from_gain(kTable, 9.0), std::sqrt(0.002 * 0.005), 1e-12);
  EXPECT_NEAR(sigma_from_gain(kTable, 6.0), 0.002, 1e-12);
}

TEST(SigmaFromGain, ClampsOutsideTheTableAndRejectsBadTables) {
  EXPECT_DOUBLE_EQ(sigma_from_gain(kTable, -5), 0.001);
  EXPECT_DOUBLE_EQ(sigma_from_gain(kTable, 40), 0.005);
  try {
    sigma_from_gain(nlohmann::json::parse(R"([{"gain_db": 0, "sigma": -1}])"), 0);
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "sensor.noise_calibration[0]");
  }
}

TEST(SelectBankPattern, PicksTheNearestSigmaOnALogScale) {
  const auto dir = std::filesystem::temp_directory_path() / "psfcam_bank_test";
  std::filesystem::create_directories(dir);
  std::ofstream(dir / "index.json") << R"({"patterns": [{"sigma": 0.001, "file": "a.json"},
    {"sigma": 0.01, "file": "b.json"}]})";
  EXPECT_EQ(select_bank_pattern(0.002, dir).filename(), "a.json");  // log distance 0.69 vs 1.61
  EXPECT_EQ(select_bank_pattern(0.005, dir).filename(), "b.json");
  EXPECT_THROW(select_bank_pattern(0.005, dir / "missing"), PipelineError);
}

TEST(SelectBankPattern, ShippedBankCoversTheThesisNoiseLevels) {
  const std::filesystem::path bank = std::filesystem::path(PSFCAM_SOURCE_DIR) / "config/apertures";
  if (!std::filesystem::exists(bank / "index.json")) GTEST_SKIP() << "bank not generated";
  for (double s : {0.0001, 0.001, 0.002, 0.005, 0.008, 0.01, 0.02, 0.03})
    EXPECT_TRUE(std::filesystem::exists(select_bank_pattern(s, bank))) << s;
}

TEST(EvaluateApertures, RanksAndNamesBadFields) {
  const nlohmann::json r = evaluate_apertures({{"patterns", {"circular", "levin2007"}}, {"sigma", 0.005}});
  ASSERT_EQ(r["results"].size(), 2u);
  EXPECT_GT(r["results"][0]["R"].get<double>(), 0.0);
  try {
    evaluate_apertures({{"sigma", 0.005}});
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.patterns");
  }
  try {
    evaluate_apertures({{"patterns", {"circular"}}, {"noise_model", "loud"}});
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.noise_model");
  }
}

TEST(OptimizeAperture, ReportsProgressAndStopsWhenCancelled) {
  std::atomic<bool> cancel{false};
  int calls = 0;
  const nlohmann::json r = optimize_aperture(
      {{"sigma", 0.005}, {"population", 40}, {"keep", 8}, {"generations", 50}, {"grid_n", 7}},
      [&](double, const nlohmann::json&) {
        if (++calls == 3) cancel.store(true);
      },
      &cancel);
  EXPECT_EQ(calls, 3);
  EXPECT_TRUE(r["cancelled"].get<bool>());
  EXPECT_EQ(r["curve"].size(), 3u);
}

TEST(OptimizeAperture, RandomLinearBaselineUsesTheGeneticBudget) {
  const nlohmann::json base = {
      {"sigma", 0.005}, {"population", 40}, {"keep", 8}, {"generations", 5}, {"grid_n", 7}};
  nlohmann::json p = base;
  const nlohmann::json ga = optimize_aperture(p, {}, nullptr);
  p["search"] = "random_linear";
  p["patience"] = 30;
  const nlohmann::json rl = optimize_aperture(p, {}, nullptr);
  EXPECT_EQ(rl["search"]["method"], "randomised linear (fig 3.2)");
  EXPECT_EQ(rl["search"]["patience"], 30);
  EXPECT_EQ(rl["curve_evaluations"], ga["curve_evaluations"]);  // 40, 72, 104, 136, 168
  EXPECT_EQ(rl["evaluations"].get<long>(), 40 + 4 * 32);
  EXPECT_EQ(rl["curve"].size(), 5u);
  p["search"] = "random";
  const nlohmann::json rs = optimize_aperture(p, {}, nullptr);
  EXPECT_EQ(rs["search"]["method"], "random patterns");
  EXPECT_EQ(rs["curve_evaluations"], ga["curve_evaluations"]);
  for (const auto& bad : {nlohmann::json("simulated_annealing"), nlohmann::json(3)}) {
    p["search"] = bad;
    try {
      optimize_aperture(p, {}, nullptr);
      FAIL() << bad;
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "params.search");
    }
  }
  nlohmann::json pair = base;
  pair["pair"] = true;
  pair["search"] = "random_linear";
  EXPECT_THROW(optimize_aperture(pair, {}, nullptr), PipelineError);
}
