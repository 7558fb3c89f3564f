// The one cancel rule of every mode (report.hpp): a run whose cancel flag is set throws Cancelled
// (field "cancel") and writes nothing into its output folder.
#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <filesystem>
#include <string>

#include "every_mode_case.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::pipeline {
namespace {

namespace fs = std::filesystem;

using psfcam::testing::ModeCase;

fs::path fresh_dir(const std::string& name) {
  const fs::path dir =
      fs::temp_directory_path() / ("psfcam_cancel_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(dir);
  return dir;
}

class CancelRule : public ::testing::TestWithParam<ModeCase> {};

TEST_P(CancelRule, ACancelledRunThrowsCancelledAndWritesNothing) {
  const ModeCase& c = GetParam();
  const fs::path session = fresh_dir(c.mode + "_session");
  sim::simulate_session(c.scene, c.mode, sim::load_rig(c.rig), {{"width", 96}, {"height", 80}, {"seed", 3}},
                        session);
  std::atomic<bool> cancel{true};
  RunContext ctx;
  ctx.session_dir = session;
  ctx.out_dir = fresh_dir(c.mode + "_out");
  ctx.params = c.params;
  ctx.cancel = &cancel;
  try {
    run_session(c.mode, ctx);
    ADD_FAILURE() << c.mode << ": a cancelled run returned a report";
  } catch (const Cancelled& e) {
    EXPECT_EQ(e.field(), "cancel");
  }
  EXPECT_TRUE(!fs::exists(ctx.out_dir) || fs::is_empty(ctx.out_dir))
      << c.mode << " wrote into " << ctx.out_dir;
  // The same run without the flag completes: the throw above came from the cancel, not the input.
  cancel = false;
  const nlohmann::json report = run_session(c.mode, ctx);
  EXPECT_EQ(report["status"], "complete");
  EXPECT_TRUE(fs::exists(ctx.out_dir / "report.json"));
  fs::remove_all(session);
  fs::remove_all(ctx.out_dir);
}

INSTANTIATE_TEST_SUITE_P(EveryMode, CancelRule, ::testing::ValuesIn(psfcam::testing::every_mode_case()),
                         psfcam::testing::mode_case_name);

}  // namespace
}  // namespace psfcam::pipeline
