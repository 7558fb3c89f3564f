// size_range=auto (the default): the coarse pass narrows the diffusion sizes to those the scene
// shows, and the full-resolution search over them must answer as the full search does. The scenes
// are synthetic pairs whose sizes are known exactly: regions of one texture, each diffused by its
// own Gaussian kernel (optics/psf.hpp, applied in the image domain).
#include <gtest/gtest.h>

#include <cmath>
#include <numbers>
#include <string>
#include <vector>

#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/report.hpp"
#include "synthetic_pair.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

constexpr int kSide = 256;

struct Region {
  cv::Rect rect;
  double size_px;
};

struct Scene {
  cv::Mat clear;
  cv::Mat diffused;
  std::vector<Region> regions;
};

// Vertical bands of equal width, band i diffused by sizes[i].
std::vector<Region> bands(const std::vector<double>& sizes) {
  std::vector<Region> out;
  const int w = kSide / static_cast<int>(sizes.size());
  for (std::size_t i = 0; i < sizes.size(); ++i)
    out.push_back({cv::Rect(static_cast<int>(i) * w, 0,
                            i + 1 == sizes.size() ? kSide - static_cast<int>(i) * w : w, kSide),
                   sizes[i]});
  return out;
}

Scene render(std::vector<Region> regions, std::uint64_t seed) {
  Scene s;
  s.clear = test::random_texture(cv::Size(kSide, kSide), seed);
  s.diffused = s.clear.clone();
  for (const Region& r : regions) {
    const cv::Mat d = test::convolve(s.clear, test::shared_diffusion_kernel(false, r.size_px));
    d(r.rect).copyTo(s.diffused(r.rect));
  }
  test::add_noise(s.clear, 0.003, seed + 1);
  test::add_noise(s.diffused, 0.003, seed + 2);
  s.regions = std::move(regions);
  return s;
}

// The defaults a user gets (size_range auto, 30 sizes over 0..max_size_px 16 px, a 12 px window),
// on a 20° Gaussian diffuser 500 mm in front of the scene.
DiffusionPairConfig user_config() {
  DiffusionPairConfig c;
  c.diffuser = {optics::DiffuserProfile::kGaussian, 20.0 * std::numbers::pi / 180.0};
  c.camera = {500.0, 55.56, 0.010, (kSide - 1) / 2.0, (kSide - 1) / 2.0};
  c.fft_threads = 1;
  return c;
}

DiffusionPairResult run(const Scene& s, const std::string& size_range, bool calibrated = true) {
  DiffusionPairConfig c = user_config();
  c.size_range = size_range;
  c.calibrate_confidence = calibrated;
  return run_diffusion_pair(s.clear, s.diffused, c);
}

const nlohmann::json& sizes_decision(const DiffusionPairResult& r) {
  for (const auto& d : r.report.at("model_order"))
    if (d.value("decision", "") == "sizes") return d;
  throw std::runtime_error("no sizes decision in model_order");
}

// Pixels at least `inset` px inside the region.
cv::Rect inner(const cv::Rect& r, int inset) {
  return cv::Rect(r.x + inset, r.y + inset, r.width - 2 * inset, r.height - 2 * inset) &
         cv::Rect(0, 0, kSide, kSide);
}

double median_finite(const cv::Mat& m) {
  std::vector<float> v;
  for (int y = 0; y < m.rows; ++y)
    for (int x = 0; x < m.cols; ++x)
      if (std::isfinite(m.at<float>(y, x))) v.push_back(m.at<float>(y, x));
  if (v.empty()) return std::nan("");
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

// Two bands at 4 and 5.5 px of the 0..16 px range: the searched run contains both with room, is
// much shorter than the full 30 sizes, and where both searches know the size they give the same
// one (the same grid, the same transform: the energies are the same), the known share and the
// confidence (calibrated and raw) stay within 2 % / 0.03 of the full search's.
TEST(DiffusionSizeRange, ANarrowSceneIsSearchedOverTheSizesItShows) {
  const Scene s = render(bands({4.0, 5.5}), 11);
  const DiffusionPairResult autor = run(s, "auto");
  const DiffusionPairResult full = run(s, "full");
  const nlohmann::json& searched = autor.report["search"]["sizes_px"];
  ASSERT_TRUE(searched.value("narrowed", false)) << autor.report["search"]["size_range"].dump();
  EXPECT_LE(searched["first"].get<double>(), 4.0 - 1.0);  // 3 steps of 0.55 px beyond the p02
  EXPECT_GE(searched["last"].get<double>(), 5.5 + 1.0);
  EXPECT_LE(searched["count"].get<int>(), 16);
  EXPECT_EQ(full.report["search"]["sizes_px"]["count"], 30);
  EXPECT_FALSE(full.report["search"]["sizes_px"].value("narrowed", true));
  // the step is the full range's
  const double step = 16.0 / 29.0;
  const double k = (searched["first"].get<double>() - 0.0) / step;
  EXPECT_NEAR(k, std::round(k), 1e-6);

  int both = 0, known_auto = 0, known_full = 0;
  double max_diff = 0.0;
  for (int y = 0; y < kSide; ++y)
    for (int x = 0; x < kSide; ++x) {
      const float a = autor.size_px.at<float>(y, x), f = full.size_px.at<float>(y, x);
      known_auto += std::isfinite(a);
      known_full += std::isfinite(f);
      if (std::isfinite(a) && std::isfinite(f)) {
        ++both;
        max_diff = std::max(max_diff, static_cast<double>(std::abs(a - f)));
      }
    }
  EXPECT_LT(max_diff, 1e-3);
  EXPECT_GE(known_auto, 0.98 * known_full);
  for (const Region& r : s.regions) {
    const cv::Rect in = inner(r.rect, 16);
    EXPECT_NEAR(median_finite(autor.size_px(in)), r.size_px, 0.15) << r.size_px;
    EXPECT_NEAR(median_finite(autor.size_px(in)), median_finite(full.size_px(in)), 0.01) << r.size_px;
    EXPECT_NEAR(median_finite(autor.confidence(in)), median_finite(full.confidence(in)), 0.03) << r.size_px;
  }
  const DiffusionPairResult auto_raw = run(s, "auto", false);
  const DiffusionPairResult full_raw = run(s, "full", false);
  for (const Region& r : s.regions) {
    const cv::Rect in = inner(r.rect, 16);
    // the raw score keeps the full search's scale (0.83 and 0.81, each 0.002 below it, when written;
    // measured against the narrowed sizes' mean alone it fell to 0.64)
    EXPECT_NEAR(median_finite(auto_raw.confidence(in)), median_finite(full_raw.confidence(in)), 0.03)
        << r.size_px;
  }
  // model_order says what decided it, with the coarse pass's figures
  const nlohmann::json& d = sizes_decision(autor);
  EXPECT_NE(d["criterion"].get<std::string>().find("narrowed"), std::string::npos) << d.dump();
  EXPECT_TRUE(d["measured"]["coarse"].contains("p02_px"));
  EXPECT_TRUE(d["measured"]["coarse"].contains("confident_fraction"));
  EXPECT_EQ(d["chosen"]["count"], searched["count"]);
}

// Bands from 1 to 15 px: the scene shows (nearly) the whole range, and (nearly) all of it is searched.
TEST(DiffusionSizeRange, ASceneSpanningTheRangeKeepsItAll) {
  const Scene s = render(bands({1.0, 4.5, 8.0, 11.5, 15.0}), 12);
  const DiffusionPairResult r = run(s, "auto");
  const nlohmann::json& searched = r.report["search"]["sizes_px"];
  EXPECT_GE(searched["count"].get<int>(), 27) << r.report["search"]["size_range"].dump();
  EXPECT_LE(searched["first"].get<double>(), 1.0);
  EXPECT_GE(searched["last"].get<double>(), 15.0);
  for (const Region& reg : s.regions)
    EXPECT_NEAR(median_finite(r.size_px(inner(reg.rect, 16))), reg.size_px, 0.3) << reg.size_px;
}

// A flat pair (no texture, only noise): the coarse pass is sure of nothing, so the full range.
TEST(DiffusionSizeRange, AFlatPairFallsBackToTheFullRange) {
  Scene s;
  s.clear = cv::Mat(kSide, kSide, CV_32FC1, cv::Scalar(0.5));
  s.diffused = s.clear.clone();
  test::add_noise(s.clear, 0.003, 1);
  test::add_noise(s.diffused, 0.003, 2);
  const DiffusionPairResult r = run(s, "auto");
  const nlohmann::json& searched = r.report["search"]["sizes_px"];
  EXPECT_FALSE(searched.value("narrowed", true));
  EXPECT_EQ(searched["count"], 30);
  const std::string why = sizes_decision(r)["criterion"];
  EXPECT_NE(why.find("full range: the coarse pass is sure of"), std::string::npos) << why;
}

// A small patch (1.4 % of the frame) at 13 px beside a field at 4 px: the coarse pass's 98th
// percentile leaves it out of the narrowed range, and its pixels must then be unknown or right,
// never a confident size at the narrowed range's end.
TEST(DiffusionSizeRange, PixelsOutsideTheNarrowedRangeAreNotConfidentlyWrong) {
  const cv::Rect patch(160, 160, 30, 30);
  const Scene s = render({{cv::Rect(0, 0, kSide, kSide), 4.0}, {patch, 13.0}}, 13);
  const DiffusionPairResult r = run(s, "auto");
  const nlohmann::json& searched = r.report["search"]["sizes_px"];
  ASSERT_TRUE(searched.value("narrowed", false)) << r.report["search"]["size_range"].dump();
  ASSERT_LT(searched["last"].get<double>(), 12.0);  // the patch is outside the searched sizes
  const cv::Mat in = r.size_px(inner(patch, 4));
  int wrong = 0;
  for (int y = 0; y < in.rows; ++y)
    for (int x = 0; x < in.cols; ++x)
      if (std::isfinite(in.at<float>(y, x)) && std::abs(in.at<float>(y, x) - 13.0f) > 1.5f) ++wrong;
  EXPECT_LE(wrong, static_cast<int>(0.05 * static_cast<double>(in.total())));
  EXPECT_GT(r.report["search"]["size_range"]["outside_fraction"].get<double>(), 0.005);
}

TEST(DiffusionSizeRange, TheModeIsValidatedNamingTheField) {
  nlohmann::json rig = {{"optics", {{"focal_length_mm", 50.0}, {"pixel_pitch_um", 10.0}}},
                        {"diffuser", {{"profile", "gaussian"}, {"angle_deg", 20.0}, {"distance_mm", 500.0}}}};
  EXPECT_EQ(config_from_rig(rig, nlohmann::json::object(), cv::Size(64, 64)).size_range, "auto");
  EXPECT_EQ(config_from_rig(rig, {{"size_range", "full"}}, cv::Size(64, 64)).size_range, "full");
  try {
    config_from_rig(rig, {{"size_range", "narrow"}}, cv::Size(64, 64));
    FAIL() << "size_range=narrow accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.size_range");
  }
  Scene s = render(bands({4.0}), 14);
  DiffusionPairConfig c = user_config();
  c.size_range = "some";
  try {
    run_diffusion_pair(s.clear, s.diffused, c);
    FAIL() << "size_range=some accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "size_range");
  }
}

// work_scale=2 (the fast preset's): the search on the pair reduced 2×. On four bands of 2.5–10 px
// the median size of each band's inner part (12 px in) comes back within 0.3 px of its truth
// (measured within 0.04 px; a size search that forgot to double its sizes would be off by half), the
// maps have the pair's size, and the report gives the searched sizes in the pair's pixels and says
// the scale.
TEST(DiffusionWorkScale, TheHalfSizeSearchFindsTheBandsSizes) {
  const Scene s = render(bands({2.5, 5.0, 7.5, 10.0}), 21);
  DiffusionPairConfig c = user_config();
  c.work_scale = 2;
  const DiffusionPairResult half = run_diffusion_pair(s.clear, s.diffused, c);
  ASSERT_EQ(half.size_px.size(), s.clear.size());
  ASSERT_EQ(half.confidence.size(), s.clear.size());
  ASSERT_TRUE(half.report["search"].contains("work_scale")) << half.report["search"].dump();
  const nlohmann::json& full_range = half.report["search"]["sizes_px"]["full"];
  EXPECT_NEAR(full_range["last"].get<double>(), 16.0, 1e-9);  // max_size_px, in the pair's px
  for (const Region& r : s.regions) {
    const double m = median_finite(half.size_px(inner(r.rect, 12)));
    EXPECT_NEAR(m, r.size_px, 0.3) << "band at " << r.size_px << " px";
  }
}

TEST(DiffusionWorkScale, AnOddSizedPairKeepsItsSizeAndTheScaleIsValidated) {
  const Scene s = render(bands({4.0, 8.0}), 22);
  const cv::Rect odd(0, 0, kSide - 1, kSide - 3);
  DiffusionPairConfig c = user_config();
  c.work_scale = 2;
  const DiffusionPairResult r = run_diffusion_pair(s.clear(odd).clone(), s.diffused(odd).clone(), c);
  EXPECT_EQ(r.size_px.size(), odd.size());
  EXPECT_EQ(r.depth_mm.size(), odd.size());
  EXPECT_TRUE(std::isfinite(r.size_px.at<float>(odd.height - 1, odd.width / 4)));  // the repeated last row
  nlohmann::json rig = {{"optics", {{"focal_length_mm", 50.0}, {"pixel_pitch_um", 10.0}}},
                        {"diffuser", {{"profile", "gaussian"}, {"angle_deg", 20.0}, {"distance_mm", 500.0}}}};
  EXPECT_EQ(config_from_rig(rig, nlohmann::json::object(), cv::Size(64, 64)).work_scale, 1);
  EXPECT_EQ(config_from_rig(rig, {{"work_scale", 2}}, cv::Size(64, 64)).work_scale, 2);
  try {
    config_from_rig(rig, {{"work_scale", 4}}, cv::Size(64, 64));
    FAIL() << "work_scale=4 accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.work_scale");
  }
}

// A size range the search cannot pad for is refused before any work, naming the field that set it.
TEST(DiffusionSizeRange, ASizeBeyondTheLimitIsRefusedNamingItsField) {
  const Scene s = render(bands({2.0, 6.0}), 91);
  for (double max_size : {201.0, 1e9}) {
    DiffusionPairConfig c = user_config();
    c.max_size_px = max_size;
    try {
      run_diffusion_pair(s.clear, s.diffused, c);
      ADD_FAILURE() << "max_size_px " << max_size << " was accepted";
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "max_size_px");
      EXPECT_NE(std::string(e.what()).find("200 px"), std::string::npos) << e.what();
    }
  }
  DiffusionPairConfig c = user_config();
  c.max_size_px = 200.0;  // the limit itself is searched (two sizes: quick)
  c.hypotheses = 2;
  EXPECT_NO_THROW(run_diffusion_pair(s.clear, s.diffused, c));
  c = user_config();
  c.depth_max_mm = 1e9;  // a far limit: the sizes come from the depth range
  try {
    run_diffusion_pair(s.clear, s.diffused, c);
    ADD_FAILURE() << "depth_max_mm 1e9 was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "depth_max_mm");
  }
}

}  // namespace
}  // namespace psfcam::pipeline::diffusion
