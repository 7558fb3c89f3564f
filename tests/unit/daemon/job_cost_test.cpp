#include "psfcam/daemon/job_cost.hpp"

#include <gtest/gtest.h>

#include <filesystem>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/daemon.hpp"
#include "psfcam/proto/protocol.hpp"

using namespace psfcam;
using nlohmann::json;

namespace {

imageio::TiffShape grey(int width, int height, std::size_t pages) {
  imageio::TiffShape s;
  s.width = width;
  s.height = height;
  s.channels = 1;
  s.pages = pages;
  s.max_page_samples = static_cast<std::uint64_t>(width) * height;
  return s;
}

std::uint64_t default_limit() {
  return config::parse_daemon_config("{}",
                                     std::filesystem::path(PSFCAM_SOURCE_DIR) / "config" / "psfcamd.json")
      .limits.max_job_bytes;
}

}  // namespace

TEST(JobCost, TheDefaultDemoSweepAndTheLongestStackAreAdmittedByDefault) {
  // The demo rig (config/rigs/sim-voicecoil.json) is 1280 x 1024; its default sweep has about 20
  // frames, and max_frames_per_stack (400) bounds every capture.
  const auto demo = daemon::pipeline_run_cost("sweep", grey(1280, 1024, 20), json::object());
  const auto longest = daemon::pipeline_run_cost("sweep", grey(1280, 1024, 400), json::object());
  EXPECT_NO_THROW(daemon::check_job_bytes("pipeline.run", demo, default_limit(), "params.params"));
  EXPECT_NO_THROW(daemon::check_job_bytes("pipeline.run", longest, default_limit(), "params.params"));
  // 20 frames: the 16-bit stack (52 MB), the float stack and its stabilised copy (210 MB), maps (84 MB).
  EXPECT_NEAR(static_cast<double>(demo.bytes), 1280.0 * 1024 * (20 * 2 + 20 * 8 + 64), 1.0);
}

TEST(JobCost, EveryModeAtItsDefaultParamsIsAdmittedAtTheDemoSize) {
  for (const char* mode : {"coded_pair", "coded_single", "diffusion_pair"}) {
    const json params = std::string(mode) == "coded_pair" ? json{{"blur_range", "1:20"}} : json::object();
    const auto c = daemon::pipeline_run_cost(mode, grey(1280, 1024, 2), params);
    EXPECT_LT(c.bytes, 1ull << 30) << mode;
    EXPECT_NO_THROW(daemon::check_job_bytes("pipeline.run", c, default_limit(), "params.params")) << mode;
  }
}

TEST(JobCost, CodedPairCountsTheCoarsePassWhenItHasMoreHypothesesThanTheCap) {
  const auto capped = daemon::pipeline_run_cost("coded_pair", grey(100, 100, 2), {{"blur_range", "1:20"}});
  EXPECT_EQ(capped.counts["hypotheses"], 60);  // PairDfdSettings::max_hypotheses
  const auto wide = daemon::pipeline_run_cost("coded_pair", grey(1280, 1024, 2),
                                              {{"blur_range", "-200:200"}, {"coarse_step_px", 0.05}});
  EXPECT_EQ(wide.counts["hypotheses"], 8001);
  try {
    daemon::check_job_bytes("pipeline.run", wide, default_limit(), "params.params");
    FAIL() << "an 8001-hypothesis pair at 1.3 MP is admitted";
  } catch (const daemon::CaptureError& e) {
    EXPECT_EQ(e.kind(), daemon::CaptureError::Kind::limit_exceeded);
    EXPECT_EQ(e.field(), "params.params");
    const proto::RpcError r = daemon::to_rpc_error(e);  // what the client gets
    EXPECT_EQ(r.code(), proto::ErrorCode::limit_exceeded);
    EXPECT_EQ(r.data()["limit"], "max_job_bytes");
    EXPECT_EQ(r.data()["value"], default_limit());
    EXPECT_EQ(r.data()["field"], "params.params");
    EXPECT_GT(r.data()["bytes"].get<std::uint64_t>(), 32ull << 30);  // 1.3 MP x 4 B x 8001 maps = 42 GB
  }
}

TEST(JobCost, AHugeDeclaredStackIsRefusedFromItsHeaderAlone) {
  const auto c = daemon::pipeline_run_cost("sweep", grey(60000, 60000, 1000), json::object());
  EXPECT_THROW(daemon::check_job_bytes("pipeline.run", c, default_limit(), "params.params"),
               daemon::CaptureError);
  const auto index = daemon::image_read_cost(grey(60000, 60000, 1));
  EXPECT_EQ(index.bytes, 4ull * 60000 * 60000);
  EXPECT_THROW(daemon::check_job_bytes("pipeline.refocus", index, default_limit(), "params.session"),
               daemon::CaptureError);
  EXPECT_NO_THROW(daemon::check_job_bytes("pipeline.refocus", daemon::image_read_cost(grey(1280, 1024, 1)),
                                          default_limit(), "x"));
}
