// Thesis §4.4.1 (Table 1): on the simulated staircase (50 mm, 10 µm pixels, 0.8–1.8 m, σ = 0.005)
// the optimised coded pair should give lower depth and all-in-focus RMSE than a circular pair
// (ratio 1.5, focused at the nearest point) and than two focal planes (0.8 m and 1.8 m), on strong
// and on weak (wood) texture. Set-up and scoring: tests/support/staircase_experiment.hpp; the
// full-size table: docs/results/coded/staircase.md (bench/coded_staircase).
//
// What holds here and what does not (256×192, seed 3; the margins below were checked on seeds
// 3–7 and at 640×480):
// - Depth: the coded pair is best on both textures, by a wide margin on the weak one.
// - All-in-focus with the prior fitted to the pair (prior_scale=auto): the coded pair is best on
//   both textures and better than the blurred input, as the thesis says.
// - All-in-focus, weak texture, with the fixed prior (scale 1e-3, the runner's default): NOT. That
//   prior is made for images of std ≈ 0.2; the wood texture has std 0.04, so every method's Wiener
//   estimate amplifies noise where the texture has no signal and all three come out worse than
//   the blurred input; two focal planes then score lowest (0.0209 against the coded pair's 0.0225)
//   because its wrong depths deblur less (with the true depths its RMSE is 0.0305, the coded
//   pair's 0.0231). Kept as a test while the fixed prior is the default.

#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <map>
#include <string>

#include "staircase_experiment.hpp"

namespace st = psfcam::testing::staircase;

namespace {

std::filesystem::path work_dir(const std::string& name) {
  return std::filesystem::temp_directory_path() /
         ("psfcam-staircase-" + name + "-" + std::to_string(::getpid()));
}

// The three methods on one texture; prints and records each score.
std::map<st::Method, st::Score> run_all(const st::Setup& setup, const std::string& tag) {
  std::map<st::Method, st::Score> out;
  const auto dir = work_dir(tag);
  for (const st::Method m : st::methods()) {
    st::Score s = st::run(m, setup, dir);
    std::printf("%s %s: depth RMSE %.1f mm, blur RMSE %.3f px, all-in-focus RMSE %.4f (input %.4f)\n",
                tag.c_str(), st::method_id(m).c_str(), s.depth_rmse_mm, s.blur_rmse_px, s.allfocus_rmse,
                s.input_rmse);
    ::testing::Test::RecordProperty(tag + "_" + st::method_id(m) + "_depth_rmse_mm",
                                    std::to_string(s.depth_rmse_mm));
    ::testing::Test::RecordProperty(tag + "_" + st::method_id(m) + "_allfocus_rmse",
                                    std::to_string(s.allfocus_rmse));
    // every pixel scored: the depth map is finite inside the border
    EXPECT_EQ(s.non_finite, 0) << st::method_id(m);
    EXPECT_GT(s.pixels, (setup.width - 2 * setup.border_px) * (setup.height - 2 * setup.border_px) - 1);
    out.emplace(m, std::move(s));
  }
  std::filesystem::remove_all(dir);
  return out;
}

double best_baseline(const std::map<st::Method, st::Score>& r, double st::Score::*field) {
  return std::min(r.at(st::Method::kCircularPair).*field, r.at(st::Method::kTwoFocalPlanes).*field);
}

}  // namespace

TEST(StaircaseComparison, WithTheFittedPriorTheCodedPairHasTheLowestDepthAndAllInFocusErrorOnStrongTexture) {
  st::Setup s;
  s.texture = "strong";
  s.fit_prior = true;
  const auto r = run_all(s, "strong-fitted-prior");
  const st::Score& coded = r.at(st::Method::kCodedPair);
  ASSERT_EQ(coded.report["prior"]["source"], "fitted") << coded.report["prior"].dump();
  // Depth: measured 46 mm against 84 (circular) and 80 (two focal planes), ratio 0.58 to the better
  // baseline (0.47–0.65 on seeds 3–7, 0.60 at 640×480); 0.8 leaves room for seeds and rounding and
  // still fails if the coded pair were merely as good.
  EXPECT_LT(coded.depth_rmse_mm, 0.8 * best_baseline(r, &st::Score::depth_rmse_mm));
  EXPECT_LT(coded.blur_rmse_px, best_baseline(r, &st::Score::blur_rmse_px));
  // All-in-focus: 0.076 against 0.118 and 0.129, ratio 0.65 (0.64–0.66 on seeds 3–7, 0.69 at
  // 640×480; with the fixed prior 0.64).
  EXPECT_LT(coded.allfocus_rmse, 0.8 * best_baseline(r, &st::Score::allfocus_rmse));
  // and it actually deblurs: the input image A (noise-free) is at 0.155 (ratio 0.49)
  EXPECT_LT(coded.allfocus_rmse, 0.6 * coded.input_rmse);
  // the fitted scale: ≈ 5e-4 for this std-0.2, |ξ|^−1.6 texture (1e-3 assumes |ξ|^−2 over a 1024²
  // frame); a factor 3 either way would mean the fit read blur or noise instead of the texture
  const double scale = coded.report["prior"]["scale"].get<double>();
  EXPECT_GT(scale, 2e-4);
  EXPECT_LT(scale, 2e-3);
}

TEST(StaircaseComparison, OnWeakTextureTheCodedPairHasTheLowestDepthErrorButTheFixedPriorOverAmplifiesNoise) {
  st::Setup s;
  s.texture = "weak";
  s.prior_scale = 1e-3;  // the fixed prior, whatever the runner's default
  const auto r = run_all(s, "weak-fixed-prior");
  const st::Score& coded = r.at(st::Method::kCodedPair);
  // Depth: 56 mm against 482 (the circular pair reads most of the wood as in focus) and 201 mm,
  // ratio 0.28 (0.20–0.28 on seeds 3–7, 0.32 at 640×480).
  EXPECT_LT(coded.depth_rmse_mm, 0.5 * best_baseline(r, &st::Score::depth_rmse_mm));
  // The thesis's all-in-focus claim does not hold with the fixed prior (header comment): every
  // method ends above the blurred input (ratios 1.24–1.36 here, 1.3–2.1 at 640×480), and two
  // focal planes is lowest. Asserted so that a change to the fixed prior's behaviour shows up here.
  for (const auto& [m, score] : r) EXPECT_GT(score.allfocus_rmse, 1.1 * score.input_rmse) << st::method_id(m);
}

TEST(StaircaseComparison, OnWeakTextureWithTheFittedPriorTheCodedPairAlsoHasTheLowestAllInFocusError) {
  st::Setup s;
  s.texture = "weak";
  s.fit_prior = true;  // prior_scale=auto
  const auto r = run_all(s, "weak-fitted-prior");
  const st::Score& coded = r.at(st::Method::kCodedPair);
  ASSERT_EQ(coded.report["prior"]["source"], "fitted") << coded.report["prior"].dump();
  // The fit reads the wood's low contrast: about 4e-5–7e-5 for the three pairs here (the scale
  // matched to its std by hand is 4e-5), against the fixed 1e-3. Below 2e-4 is what separates a
  // fit of the texture from the fixed prior (every method then fails, test above).
  for (const auto& [m, score] : r)
    EXPECT_LT(score.report["prior"]["scale"].get<double>(), 2e-4) << st::method_id(m);
  // depth still best: 70 mm against 505 and 232 (ratio 0.30; 0.23–0.33 on seeds 3–7, 0.38 at 640×480)
  EXPECT_LT(coded.depth_rmse_mm, 0.5 * best_baseline(r, &st::Score::depth_rmse_mm));
  // All-in-focus 0.0098: below the input's 0.0166 (ratio 0.59; 0.52–0.63 on seeds 3–7, 0.64 at
  // 640×480) and the circular pair's 0.0147 (0.67; 0.57–0.67, 0.65 at 640×480).
  EXPECT_LT(coded.allfocus_rmse, 0.75 * coded.input_rmse);
  EXPECT_LT(coded.allfocus_rmse, 0.75 * r.at(st::Method::kCircularPair).allfocus_rmse);
  // Against two focal planes (0.0108) the ratio is 0.91 here, 0.75–0.94 on seeds 3–7 and 0.86 at
  // 640×480: lower on every seed, with 3 % to spare on the worst.
  EXPECT_LT(coded.allfocus_rmse, 0.97 * r.at(st::Method::kTwoFocalPlanes).allfocus_rmse);
  // every method deblurs once the prior fits (none above its input, as all were with the fixed one)
  for (const auto& [m, score] : r) EXPECT_LT(score.allfocus_rmse, score.input_rmse) << st::method_id(m);
}

// Two focal planes end to end: the simulator's two_focal_planes baseline written as a session, the
// coded_pair runner reading both frames' focus distances from meta.json and mapping each blur
// hypothesis to two blur sizes through the lens (physical noise, shot model).
TEST(StaircaseComparison, TwoFocalPlanesRunFromASimulatedSession) {
  st::Setup s;
  s.texture = "strong";
  s.noise = st::NoiseProtocol::kPhysical;
  const auto dir = work_dir("two-planes-session");
  const st::Score r = st::run(st::Method::kTwoFocalPlanes, s, dir);
  std::filesystem::remove_all(dir);
  ASSERT_EQ(r.report["blur_map"]["kind"], "two_focus") << r.report.dump();
  EXPECT_NEAR(r.report["blur_map"]["focus_a_m"].get<double>(), 0.8, 1e-6);
  EXPECT_NEAR(r.report["blur_map"]["focus_b_m"].get<double>(), 1.8, 1e-6);
  // image B's blur over the hypothesis range 0 … 26.5 px: from −24.6 px (0.8 m) to +0.9 px
  EXPECT_NEAR(r.report["blur_map"]["blur_range_b_px"][0].get<double>(), -24.63, 0.05);
  // Measured 1.80 px and 75 mm. Were B's blur taken equal to A's (the same-focus map), the pair
  // would look like one aperture at one focus and the depth would be noise: the bounds leave
  // 40 % for seeds and fail long before that.
  EXPECT_LT(r.blur_rmse_px, 2.5);
  EXPECT_LT(r.depth_rmse_mm, 110.0);
}
