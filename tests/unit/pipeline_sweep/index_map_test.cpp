#include "psfcam/pipeline/sweep/index_map.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"
#include "synthetic_stack.hpp"

namespace psfcam::pipeline::sweep {
namespace {
using namespace testing;

TEST(IndexMap, SingleScaleRecoversStaircaseOnTexture) {
  const cv::Size size(128, 96);
  const cv::Mat sharp = one_over_f_texture(size, 21);
  const cv::Mat truth = staircase_index(size, 4, 2.0f, 17.0f);
  const auto stack = render_stack(sharp, truth, 20, 0.7, 0.002, 7);
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const ScaleIndexMap m = index_map_at_scale(stack.frames, aif, 5);
  const cv::Mat idx = refine_subframe(m);
  const double ok = fraction_within(idx, truth, 1.0);
  std::printf("single scale within ±1: %.4f\n", ok);
  // The target for textured pixels; band edges (blur mixes neighbours over ~r px) are
  // the only place a miss is expected.
  EXPECT_GE(ok, 0.95);
}

// The guided filter of each cost slice (guide: the in-focus image) averages the cost over a surface
// beyond the (2r+1)² box without carrying it across the in-focus image's edges: on a slanted plane
// of weak texture in noise the single-scale arg-min is right on more pixels with it.
TEST(IndexMap, GuidedCostFilterHelpsWeakTextureInNoise) {
  const cv::Size size(128, 96);
  const cv::Mat sharp = 0.5 + 0.1 * (one_over_f_texture(size, 23) - 0.5);
  cv::Mat truth(size, CV_32F);
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x) truth.at<float>(y, x) = 2.0f + 15.0f * x / (size.width - 1.0f);
  const auto stack = render_stack(sharp, truth, 20, 0.7, 0.02, 9);
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const double box =
      fraction_within(refine_subframe(index_map_at_scale(stack.frames, aif, 5)), truth, 1.0, {}, 6);
  const double guided = fraction_within(
      refine_subframe(index_map_at_scale(stack.frames, aif, 5, false, Similarity::ncc, 8, 1e-3)), truth, 1.0,
      {}, 6);
  std::printf("weak slanted texture in noise, within ±1: box %.4f, guided %.4f\n", box, guided);
  EXPECT_GT(guided, box + 0.1);  // measured 0.39 → 0.55
}

// The running arg-min over the frames (eq 6.15) against the brute force over every frame's cost
// slice, each slice the cost of a one-frame stack (the same filters on the same reference): the
// least cost and its frame (the first of equals), its neighbours' costs (∞ beyond an end), the mean
// and the least cost more than two frames from the minimum. Frames in an order that puts minima at
// both ends and in the middle, and guided costs (the defaults').
static void check_running_argmin_against_brute_force(int count) {
  SCOPED_TRACE(std::to_string(count) + " frames");
  const cv::Size size(96, 72);
  const cv::Mat truth = staircase_index(size, 4, 0.0f, 19.0f);
  auto stack = render_stack(one_over_f_texture(size, 31), truth, 20, 0.7, 0.01, 13);
  stack.frames.resize(static_cast<std::size_t>(count));
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const int n = static_cast<int>(stack.frames.size());
  const ScaleIndexMap m = index_map_at_scale(stack.frames, aif, 5, false, Similarity::ncc, 8, 1e-3);
  std::vector<cv::Mat> slice(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i)
    slice[static_cast<std::size_t>(i)] = index_map_at_scale({stack.frames[static_cast<std::size_t>(i)]}, aif,
                                                            5, false, Similarity::ncc, 8, 1e-3)
                                             .cost_best;
  const float inf = std::numeric_limits<float>::infinity();
  int at_ends = 0, mismatches = 0;
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x) {
      int best = 0;
      double sum = 0.0;
      for (int i = 0; i < n; ++i) {
        const float c = slice[static_cast<std::size_t>(i)].at<float>(y, x);
        sum += c;
        if (c < slice[static_cast<std::size_t>(best)].at<float>(y, x)) best = i;
      }
      float far = inf;
      for (int i = 0; i < n; ++i)
        if (std::abs(i - best) > 2) far = std::min(far, slice[static_cast<std::size_t>(i)].at<float>(y, x));
      const auto cost = [&](int i) {
        return i < 0 || i >= n ? inf : slice[static_cast<std::size_t>(i)].at<float>(y, x);
      };
      at_ends += best == 0 || best == n - 1;
      const bool same =
          m.best_frame.at<int>(y, x) == best && m.cost_best.at<float>(y, x) == cost(best) &&
          m.cost_before.at<float>(y, x) == cost(best - 1) && m.cost_after.at<float>(y, x) == cost(best + 1) &&
          m.cost_far.at<float>(y, x) == far &&
          std::abs(m.cost_mean.at<float>(y, x) - sum / n) <= 1e-5 * std::max(1.0, std::abs(sum / n));
      mismatches += !same;
    }
  EXPECT_GT(at_ends, 0);  // the staircase spans the stack: some minima lie at its ends
  EXPECT_EQ(mismatches, 0);
}

// The running argmin takes the frames two at a time (and an odd count's last one alone): every map
// it keeps is the brute force's over the cost slices of single frames, for an even and an odd count.
TEST(IndexMap, RunningArgminMatchesTheBruteForceOverEverySlice) {
  for (const int count : {20, 19}) check_running_argmin_against_brute_force(count);
}

// The rows are split into stripes, two per worker (more for wide frames, whose stripes are kept
// to about 128 K pixels), and each stripe reads `halo` rows beyond its
// own: enough for every filter the cost passes through (the high-pass with its prefilter, the
// (2r+1)² window and the guided filter's two boxes), with the cost of those rows formed as in their
// own stripe. So the maps do not depend on the split (the worker count); only the box filters'
// running sums restart at each stripe, which moves a cost by a rounding at most. Split wrongly (a
// halo too short, or halo rows left without their correlation normalised) the rows beside each
// seam get other costs, often another frame.
TEST(IndexMap, TheSplitIntoStripesDoesNotChangeTheMaps) {
  const cv::Size size(96, 160);
  const cv::Mat truth = staircase_index(size, 4, 0.0f, 19.0f);
  const auto stack = render_stack(one_over_f_texture(size, 41), truth, 20, 0.7, 0.01, 17);
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const int saved = cv::getNumThreads();
  for (bool prefilter : {false, true}) {
    ScaleIndexMap split[2];
    for (int w = 0; w < 2; ++w) {
      cv::setNumThreads(w == 0 ? 1 : 5);  // 2 stripes, then 10
      split[w] = index_map_at_scale(stack.frames, aif, 5, prefilter, Similarity::ncc, 8, 1e-3);
    }
    cv::setNumThreads(saved);
    EXPECT_EQ(cv::countNonZero(split[0].best_frame != split[1].best_frame), 0) << "prefilter " << prefilter;
    EXPECT_LE(cv::norm(split[0].cost_best, split[1].cost_best, cv::NORM_INF), 1e-5)
        << "prefilter " << prefilter;
    EXPECT_LE(cv::norm(split[0].cost_far, split[1].cost_far, cv::NORM_INF), 1e-5)
        << "prefilter " << prefilter;
  }
}

TEST(IndexMap, SupportedLevelsFollowImageSize) {
  EXPECT_EQ(supported_levels({1280, 1024}, 7, 5), 5);  // 1024 → 64 px at level 4, 32 < 44 at level 5
  EXPECT_EQ(supported_levels({256, 192}, 7, 5), 3);    // 192 → 48 at level 2
  EXPECT_EQ(supported_levels({4000, 3000}, 7, 5), 7);  // capped by k
  EXPECT_EQ(supported_levels({20, 20}, 7, 5), 1);
  EXPECT_EQ(supported_levels({1280, 1024}, 7, 2),
            6);  // a smaller window allows more levels (32 ≥ 20 at level 5)
}

TEST(IndexMap, MergeKeepsOnlyConsistentIndices) {
  cv::Mat a(2, 2, CV_32F, cv::Scalar(5.0f)), b = a.clone(), c = a.clone();
  b.at<float>(0, 1) = 5.9f;  // within τ = 1
  c.at<float>(1, 0) = 6.0f;  // spread 1.0, not < τ
  const cv::Mat d0 = merge_consistent({a, b, c}, 1.0);
  EXPECT_FLOAT_EQ(d0.at<float>(0, 0), 5.0f);
  EXPECT_FLOAT_EQ(d0.at<float>(0, 1), 5.0f);
  EXPECT_TRUE(std::isnan(d0.at<float>(1, 0)));
}

TEST(IndexMap, AbstainingLevelDoesNotVeto) {
  cv::Mat a(1, 3, CV_32F, cv::Scalar(5.0f)), b = a.clone();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  b.at<float>(0, 0) = nan;   // level 1 abstains: level 0's index stands
  b.at<float>(0, 1) = 9.0f;  // level 1 takes part and disagrees: vetoed
  a.at<float>(0, 2) = nan;   // level 0 cannot resolve: never reliable
  const cv::Mat d0 = merge_consistent({a, b}, 1.0);
  EXPECT_FLOAT_EQ(d0.at<float>(0, 0), 5.0f);
  EXPECT_TRUE(std::isnan(d0.at<float>(0, 1)));
  EXPECT_TRUE(std::isnan(d0.at<float>(0, 2)));
  EXPECT_DOUBLE_EQ(level_agreement(a, b, 1.0), 0.0);  // the one pixel both resolve disagrees
}

TEST(IndexMap, FlatCostCurveDoesNotResolveOneFrame) {
  ScaleIndexMap m;
  m.best_frame = (cv::Mat_<int>(1, 3) << 4, 4, 0);
  m.cost_best = (cv::Mat_<float>(1, 3) << 1.0f, 1.0f, 1.0f);
  const float inf = std::numeric_limits<float>::infinity();
  m.cost_before = (cv::Mat_<float>(1, 3) << 1.5f, 1.05f, inf);
  m.cost_after = (cv::Mat_<float>(1, 3) << 1.5f, 1.05f, 1.5f);
  // Curvatures 1.0, 0.1 and (one-sided) 1.0: rises at ±1 frame of 0.5, 0.05 and 0.5 of S_best.
  const cv::Mat r = resolves_index(m, 1.0, 0.1);
  EXPECT_EQ(r.at<unsigned char>(0, 0), 255);
  EXPECT_EQ(r.at<unsigned char>(0, 1), 0);
  EXPECT_EQ(r.at<unsigned char>(0, 2), 255);
}

TEST(IndexMap, LevelsStopWhereTheyCannotResolveTheBlurChange) {
  // A slow sweep at full size: 0.35 px more blur per frame. From level 2 on the change per frame
  // is below 0.1 px in the level's own pixels, and those levels disagree with level 0 on most
  // pixels; they must not be used (the old all-levels check kept < 30 % of the indices here).
  const cv::Size size(512, 384);
  const cv::Mat truth = staircase_index(size, 4, 3.0f, 16.0f);
  const auto stack = render_stack(one_over_f_texture(size, 25), truth, 20, 0.35, 0.002, 11);
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const MultiScaleIndex ms = multiscale_index_maps(stack.frames, aif, IndexMapParams{});
  const cv::Mat known = ms.reliable == ms.reliable;
  const double density = cv::countNonZero(known) / static_cast<double>(size.area());
  const double ok = fraction_within(ms.reliable, truth, 1.0, known);
  std::printf("slow sweep: levels used %d of %d, reliable density %.3f, correct where known %.4f\n",
              ms.levels_used, ms.report.model["levels_supported"].get<int>(), density, ok);
  EXPECT_LT(ms.levels_used, ms.report.model["levels_supported"].get<int>());
  EXPECT_GT(density, 0.6);  // most textured indices survive (band edges and abstentions do not)
  EXPECT_GE(ok, 0.98);      // and the survivors are right
}

// The caller's reductions of the frames (the stabiliser's) stand in for the stage's own: the maps
// are the same to the bit. Reductions of the wrong size or count are ignored, not used.
TEST(IndexMap, GivenLevelOneFramesGiveTheMapsOfTheStagesOwn) {
  const cv::Size size(256, 192);
  const cv::Mat truth = staircase_index(size, 3, 4.0f, 14.0f);
  const auto stack = render_stack(one_over_f_texture(size, 23), truth, 12, 0.7, 0.002, 9);
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const MultiScaleIndex own = multiscale_index_maps(stack.frames, aif, IndexMapParams{});
  ASSERT_GE(own.levels_used, 2);
  std::vector<cv::Mat> level1(stack.frames.size());
  for (std::size_t i = 0; i < level1.size(); ++i) cv::pyrDown(stack.frames[i], level1[i]);
  std::vector<cv::Mat> short_one(level1.begin(), level1.end() - 1);
  const MultiScaleIndex given = multiscale_index_maps(stack.frames, aif, IndexMapParams{}, {}, level1);
  const MultiScaleIndex ignored = multiscale_index_maps(stack.frames, aif, IndexMapParams{}, {}, short_one);
  EXPECT_EQ(given.report.model["level1_frames"], "the stabiliser's reductions");
  EXPECT_EQ(ignored.report.model["level1_frames"], "reduced here");
  for (const MultiScaleIndex* m : {&given, &ignored}) {
    EXPECT_EQ(m->levels_used, own.levels_used);
    const cv::Mat differ = (m->reliable != own.reliable) & (own.reliable == own.reliable);
    EXPECT_EQ(cv::countNonZero(differ), 0);
    EXPECT_EQ(cv::countNonZero((m->reliable == m->reliable) != (own.reliable == own.reliable)), 0);
  }
}

TEST(IndexMap, MultiScaleReliableMapIsCorrectWhereDefined) {
  const cv::Size size(128, 96);
  const cv::Mat sharp = one_over_f_texture(size, 23);
  const cv::Mat truth = staircase_index(size, 3, 4.0f, 14.0f);
  const auto stack = render_stack(sharp, truth, 20, 0.7, 0.002, 9);
  const cv::Mat aif = all_in_focus(stack.frames, AllInFocusParams{}).image;
  const MultiScaleIndex ms = multiscale_index_maps(stack.frames, aif, IndexMapParams{});
  EXPECT_EQ(ms.levels_used, 2);  // 96 px: level 1 (48 px) keeps ≥ 44 px
  cv::Mat known = ms.reliable == ms.reliable;
  const double density = cv::countNonZero(known) / static_cast<double>(size.area());
  const double ok = fraction_within(ms.reliable, truth, 1.0, known);
  std::printf("reliable density %.3f, correct where known %.4f\n", density, ok);
  EXPECT_GT(density, 0.5);  // a textured scene keeps most indices (fig. 6.8 c)
  EXPECT_GE(ok, 0.98);      // consistency across scales is what makes them reliable
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
