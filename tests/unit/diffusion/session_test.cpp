#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::pipeline {
namespace {

namespace fs = std::filesystem;

fs::path fresh_dir(const std::string& name) {
  const fs::path dir =
      fs::temp_directory_path() / ("psfcam_diffusion_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  return dir;
}

nlohmann::json read_json(const fs::path& p) {
  std::ifstream in(p);
  return nlohmann::json::parse(in);
}

void simulate_cards(const fs::path& dir) {
  nlohmann::json rig = sim::load_rig("sim-lcos");
  sim::simulate_session("cards", "diffusion_pair", rig, {{"width", 128}, {"height", 96}, {"seed", 2}}, dir);
}

TEST(DiffusionPairSession, WritesMapsPreviewsAndReportWithReflection) {
  const fs::path dir = fresh_dir("session");
  simulate_cards(dir);
  RunContext ctx;
  ctx.session_dir = dir;
  ctx.out_dir = dir / "out";
  ctx.params = {{"depth_min_mm", 0.5}, {"depth_max_mm", 3.0}, {"hypotheses", 12}};
  double last_progress = 0.0;
  ctx.progress = [&last_progress](double f, const std::string&) { last_progress = f; };
  const nlohmann::json report = run_session("diffusion_pair", ctx);
  for (const char* f : {"diffusion.tif", "depth.tif", "confidence.tif", "diffusion.png", "depth.png",
                        "confidence.png", "report.json"}) {
    EXPECT_TRUE(fs::exists(ctx.out_dir / f)) << f;
  }
  EXPECT_DOUBLE_EQ(last_progress, 1.0);
  const auto depth = imageio::read_tiff(ctx.out_dir / "depth.tif");
  ASSERT_EQ(depth.size(), 1u);
  EXPECT_EQ(depth[0].type(), CV_32FC1);
  EXPECT_EQ(depth[0].size(), cv::Size(128, 96));
  const nlohmann::json on_disk = read_json(ctx.out_dir / "report.json");
  EXPECT_EQ(on_disk["mode"], "diffusion_pair");
  EXPECT_EQ(on_disk["frames"]["order_from"], "frames[].diffuser_in");
  // the simulator's diffuser passes 90 %: a ≈ 0.9, b ≈ 0
  EXPECT_NEAR(on_disk["reflection"]["a"].get<double>(), 0.9, 0.05);
  EXPECT_NEAR(on_disk["reflection"]["b"].get<double>(), 0.0, 0.03);
  EXPECT_EQ(on_disk["search"]["sizes_px"]["count"], 12);
  const double median = on_disk["quality"]["depth_mm"]["median"].get<double>();
  EXPECT_GT(median, 0.9);  // the cards lie 1.0–2.16 mm behind the diffuser
  EXPECT_LT(median, 2.3);
  fs::remove_all(dir);
}

TEST(DiffusionPairSession, RejectsSessionsThatAreNotAPair) {
  const fs::path dir = fresh_dir("bad");
  simulate_cards(dir);
  RunContext ctx;
  ctx.session_dir = dir;
  // both frames marked as diffused
  nlohmann::json meta = read_json(dir / "meta.json");
  meta["frames"][0]["diffuser_in"] = true;
  std::ofstream(dir / "meta.json") << meta.dump();
  try {
    run_session("diffusion_pair", ctx);
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "meta.json frames[].diffuser_in");
  }
  // three pages
  auto pages = imageio::read_tiff(dir / "frames.tif");
  pages.push_back(pages[0]);
  imageio::write_tiff(dir / "frames.tif", pages);
  try {
    run_session("diffusion_pair", ctx);
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "frames.tif");
  }
  // no diffuser in the rig
  pages.pop_back();
  imageio::write_tiff(dir / "frames.tif", pages);
  meta["frames"][0]["diffuser_in"] = false;
  meta["rig"].erase("diffuser");
  std::ofstream(dir / "meta.json") << meta.dump();
  try {
    run_session("diffusion_pair", ctx);
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "rig.diffuser");
  }
  fs::remove_all(dir);
}

TEST(DiffusionPairConfig, ReadsRigDiffuserAndFwhmAndParams) {
  nlohmann::json rig = {{"optics", {{"focal_length_mm", 50.0}, {"pixel_pitch_um", 8.0}}},
                        {"diffuser", {{"profile", "gaussian"}, {"fwhm_deg", 47.0}, {"distance_mm", 500.0}}}};
  const auto c = diffusion::config_from_rig(rig, {{"hypotheses", 20}}, cv::Size(101, 51));
  EXPECT_NEAR(c.diffuser.angle_rad * 180.0 / M_PI, 47.0 / 2.3548200450309493, 1e-9);
  EXPECT_NEAR(c.camera.lens_sensor_mm, 50.0 * 500.0 / 450.0, 1e-9);  // focused on the diffuser plane
  EXPECT_DOUBLE_EQ(c.camera.principal_x_px, 50.0);
  EXPECT_EQ(c.hypotheses, 20);
  const auto p = diffusion::config_from_rig(rig, {{"diffuser", "pillbox:5deg"}}, cv::Size(10, 10));
  EXPECT_EQ(p.diffuser.profile, optics::DiffuserProfile::kPillbox);
  // report.json's model_order says where the profile came from; a FWHM rates a Gaussian, and a rig
  // that says neither has the profile chosen from the data.
  EXPECT_EQ(c.profile_from, "rig.diffuser.profile");
  EXPECT_EQ(p.profile_from, "params.diffuser");
  EXPECT_FALSE(c.choose_profile);
  EXPECT_FALSE(p.choose_profile);
  nlohmann::json rated = rig;
  rated["diffuser"].erase("profile");
  const auto r = diffusion::config_from_rig(rated, {}, cv::Size(10, 10));
  EXPECT_EQ(r.diffuser.profile, optics::DiffuserProfile::kGaussian);
  EXPECT_FALSE(r.choose_profile);
  EXPECT_EQ(r.profile_from, "rig.diffuser.fwhm_deg (a FWHM rates a gaussian)");
  nlohmann::json unsaid = rated;
  unsaid["diffuser"].erase("fwhm_deg");
  unsaid["diffuser"]["angle_deg"] = 5.0;
  const auto u = diffusion::config_from_rig(unsaid, {}, cv::Size(10, 10));
  EXPECT_TRUE(u.choose_profile);
  EXPECT_EQ(u.profile_from.rfind("not given: ", 0), 0u) << u.profile_from;
  EXPECT_FALSE(
      diffusion::config_from_rig(unsaid, {{"diffuser", "gaussian:5deg"}}, cv::Size(10, 10)).choose_profile);
  try {
    diffusion::config_from_rig(rig, {{"diffuser", "cloud:5"}}, cv::Size(10, 10));
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.diffuser");
  }
  rig["optics"].erase("pixel_pitch_um");
  try {
    diffusion::config_from_rig(rig, {}, cv::Size(10, 10));
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "rig.optics.pixel_pitch_um");
  }
}

}  // namespace
}  // namespace psfcam::pipeline
