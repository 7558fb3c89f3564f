#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"
#include "synthetic_stack.hpp"

#include <gtest/gtest.h>

#include <cmath>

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

TEST(IndexMap, SupportedLevelsFollowImageSize) {
  EXPECT_EQ(supported_levels({1280, 1024}, 7, 5), 5);  // 1024 → 64 px at level 4, 32 < 44 at level 5
  EXPECT_EQ(supported_levels({256, 192}, 7, 5), 3);    // 192 → 48 at level 2
  EXPECT_EQ(supported_levels({4000, 3000}, 7, 5), 7);  // capped by k
  EXPECT_EQ(supported_levels({20, 20}, 7, 5), 1);
  EXPECT_EQ(supported_levels({1280, 1024}, 7, 2), 6);  // a smaller window allows more levels (32 ≥ 20 at level 5)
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
