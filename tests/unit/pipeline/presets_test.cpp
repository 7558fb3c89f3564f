// Presets: every mode takes fast, balanced and best; a preset's keys are valid keys of its mode
// and run; the caller's keys win over the preset's; the report names the preset; a name that is
// not a preset is refused by field, listing the known ones, before any work.
#include "psfcam/pipeline/presets.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <string>

#include "every_mode_case.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::pipeline {
namespace {

namespace fs = std::filesystem;

TEST(Presets, BalancedIsTheDefaultsAndTheCallersKeysWin) {
  const nlohmann::json none = apply_preset("sweep", nlohmann::json());
  EXPECT_EQ(none, (nlohmann::json{{"preset", "balanced"}}));
  EXPECT_EQ(sweep::to_json(sweep::parse_sweep_params(nlohmann::json())),
            sweep::to_json(sweep::parse_sweep_params({{"preset", "balanced"}})));
  for (const auto& mode : {"sweep", "coded_pair", "coded_single", "diffusion_pair"}) {
    // The measured modes have all three, fastest first; coded_single only its defaults.
    const std::size_t want = std::string(mode) == "coded_single" ? 1 : preset_names().size();
    ASSERT_EQ(mode_presets(mode).size(), want) << mode;
    for (std::size_t i = 0; want > 1 && i < want; ++i)
      EXPECT_EQ(mode_presets(mode)[i].name, preset_names()[i]);
    EXPECT_EQ(apply_preset(mode, nlohmann::json::object())["preset"], kDefaultPreset) << mode;
    for (const auto& p : mode_presets(mode)) {
      EXPECT_FALSE(p.summary.empty()) << mode << " " << p.name;
      if (p.name == std::string(kDefaultPreset))
        EXPECT_TRUE(p.params.empty()) << mode << ": balanced is the defaults";
      else
        EXPECT_FALSE(p.params.empty()) << mode << " " << p.name << " sets nothing";
      // A key the caller sets overrides the preset's own value for it.
      for (const auto& [k, v] : p.params.items()) {
        nlohmann::json given = {{"preset", p.name}, {k, "caller"}};
        EXPECT_EQ(apply_preset(mode, given)[k], "caller") << mode << " " << p.name << " " << k;
      }
    }
  }
  // The sweep's presets differ from the defaults where they say, and nowhere else.
  const nlohmann::json base = sweep::to_json(sweep::parse_sweep_params(nlohmann::json()));
  for (const auto& p : mode_presets("sweep")) {
    const nlohmann::json got = sweep::to_json(sweep::parse_sweep_params({{"preset", p.name}}));
    EXPECT_EQ(got["preset"], p.name);
    for (const auto& [k, v] : base.items()) {
      if (k == "preset") continue;
      if (p.params.contains(k))
        EXPECT_EQ(got[k], sweep::to_json(sweep::parse_sweep_params({{k, p.params[k]}}))[k])
            << p.name << " " << k;
      else
        EXPECT_EQ(got[k], v) << p.name << " changed " << k;
    }
  }
}

TEST(Presets, AnUnknownOrMistypedPresetIsRefusedByField) {
  for (const auto& mode : {"sweep", "coded_pair", "coded_single", "diffusion_pair"}) {
    try {
      apply_preset(mode, {{"preset", "fastest"}});
      ADD_FAILURE() << mode << " took preset 'fastest'";
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "params.preset");
      const char* known =
          std::string(mode) == "coded_single" ? "known: balanced)" : "known: fast, balanced, best)";
      EXPECT_NE(std::string(e.what()).find(known), std::string::npos) << e.what();
    }
    try {
      apply_preset(mode, {{"preset", 3}});
      ADD_FAILURE() << mode << " took preset 3";
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "params.preset");
    }
  }
  try {  // a client's long name is not echoed whole
    apply_preset("sweep", {{"preset", std::string(100000, 'x')}});
    ADD_FAILURE() << "took a 100000-character preset";
  } catch (const PipelineError& e) {
    EXPECT_LT(std::string(e.what()).size(), 300u);
  }
  EXPECT_THROW(apply_preset("sweep", nlohmann::json::array()), PipelineError);
  EXPECT_THROW(mode_presets("video"), PipelineError);
}

using psfcam::testing::ModeCase;

class EveryModesPresets : public ::testing::TestWithParam<ModeCase> {};

// Each preset runs end to end on a small simulated session of its mode, and the report says which.
TEST_P(EveryModesPresets, RunAndAreNamedInTheReport) {
  const ModeCase& c = GetParam();
  const fs::path tmp =
      fs::temp_directory_path() / ("psfcam_presets_" + c.mode + "_" + std::to_string(::getpid()));
  fs::remove_all(tmp);
  sim::simulate_session(c.scene, c.mode, sim::load_rig(c.rig), {{"width", 96}, {"height", 80}, {"seed", 4}},
                        tmp / "session");
  for (const auto& preset : mode_presets(c.mode)) {
    const std::string& name = preset.name;
    RunContext ctx;
    ctx.session_dir = tmp / "session";
    ctx.out_dir = tmp / ("out-" + name);
    ctx.params = c.params;
    ctx.params["preset"] = name;
    const nlohmann::json report = run_session(c.mode, ctx);
    EXPECT_EQ(report["status"], "complete") << name;
    const nlohmann::json named = c.mode == "sweep" ? report["parameters"]["preset"] : report["preset"];
    EXPECT_EQ(named, name) << c.mode;
  }
  // Unknown, and nothing is written.
  RunContext ctx;
  ctx.session_dir = tmp / "session";
  ctx.out_dir = tmp / "out-bad";
  ctx.params = c.params;
  ctx.params["preset"] = "quick";
  try {
    run_session(c.mode, ctx);
    ADD_FAILURE() << c.mode << " ran preset 'quick'";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.preset");
  }
  EXPECT_TRUE(!fs::exists(ctx.out_dir) || fs::is_empty(ctx.out_dir));
  fs::remove_all(tmp);
}

INSTANTIATE_TEST_SUITE_P(Modes, EveryModesPresets, ::testing::ValuesIn(psfcam::testing::every_mode_case()),
                         psfcam::testing::mode_case_name);

}  // namespace
}  // namespace psfcam::pipeline
