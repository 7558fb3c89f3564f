// Every mode refuses a parameter it does not know, naming it, before any work and without
// writing anything: a misspelt `--set` key is an error, never silently ignored.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <ostream>
#include <string>

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::pipeline {
namespace {

namespace fs = std::filesystem;

struct KeyCase {
  std::string mode, scene, rig;
  nlohmann::json params;  // valid parameters plus one misspelt key
  std::string bad_key;
};

void PrintTo(const KeyCase& c, std::ostream* os) { *os << c.mode; }

class UnknownKeys : public ::testing::TestWithParam<KeyCase> {};

TEST_P(UnknownKeys, AMisspeltKeyIsRefusedByNameAndNothingIsWritten) {
  const KeyCase& c = GetParam();
  const fs::path tmp =
      fs::temp_directory_path() / ("psfcam_keys_" + c.mode + "_" + std::to_string(::getpid()));
  fs::remove_all(tmp);
  sim::simulate_session(c.scene, c.mode, sim::load_rig(c.rig), {{"width", 96}, {"height", 80}, {"seed", 4}},
                        tmp / "session");
  RunContext ctx;
  ctx.session_dir = tmp / "session";
  ctx.out_dir = tmp / "out";
  ctx.params = c.params;
  ctx.params[c.bad_key] = 5;
  try {
    run_session(c.mode, ctx);
    ADD_FAILURE() << c.mode << " accepted the unknown key " << c.bad_key;
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params." + c.bad_key);
    EXPECT_NE(std::string(e.what()).find("known:"), std::string::npos) << e.what();
  }
  EXPECT_TRUE(!fs::exists(ctx.out_dir) || fs::is_empty(ctx.out_dir));
  // Without the misspelt key the same parameters run: the refusal was the key's.
  ctx.params.erase(c.bad_key);
  EXPECT_EQ(run_session(c.mode, ctx)["status"], "complete");
  fs::remove_all(tmp);
}

INSTANTIATE_TEST_SUITE_P(
    EveryMode, UnknownKeys,
    ::testing::Values(KeyCase{"sweep", "plane", "sim-voicecoil", nlohmann::json::object(), "edge_refne"},
                      KeyCase{"coded_pair", "plane", "sim-lcos", {{"blur_range", "0:6"}}, "windw_px"},
                      KeyCase{"coded_single", "plane", "sim-lcos", {{"blur_range", "0:6"}}, "metod"},
                      KeyCase{"diffusion_pair", "cards", "sim-lcos", nlohmann::json::object(), "hypothesis"}),
    [](const ::testing::TestParamInfo<KeyCase>& info) { return info.param.mode; });

}  // namespace
}  // namespace psfcam::pipeline
