#include "psfcam/pipeline/sweep/refine.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/edge_refine.hpp"
#include "psfcam/pipeline/sweep/refocus.hpp"

namespace psfcam::pipeline::sweep {
namespace {

TEST(SubFrame, ParabolaVertexIsExactForQuadraticCost) {
  // cost(t) = (t − 0.3)² sampled at −1, 0, 1 → vertex at 0.3 exactly.
  auto c = [](double t) { return static_cast<float>((t - 0.3) * (t - 0.3)); };
  EXPECT_NEAR(parabola_offset(c(-1), c(0), c(1)), 0.3f, 1e-6f);
  EXPECT_FLOAT_EQ(parabola_offset(std::numeric_limits<float>::infinity(), 1.0f, 2.0f), 0.0f);  // stack end
  EXPECT_FLOAT_EQ(parabola_offset(1.0f, 1.0f, 1.0f), 0.0f);  // flat: no information
}

TEST(SubFrame, RefinementAddsOffsetToBestFrame) {
  ScaleIndexMap m;
  m.best_frame = cv::Mat(1, 1, CV_32S, cv::Scalar(4));
  m.cost_before = cv::Mat(1, 1, CV_32F, cv::Scalar(2.0f));
  m.cost_best = cv::Mat(1, 1, CV_32F, cv::Scalar(1.0f));
  m.cost_after = cv::Mat(1, 1, CV_32F, cv::Scalar(1.5f));
  // vertex offset 0.5·(2 − 1.5)/(2 − 2 + 1.5) = 1/6
  EXPECT_NEAR(refine_subframe(m).at<float>(0, 0), 4.0f + 1.0f / 6.0f, 1e-6f);
}

TEST(Depth, InterpolatesInReciprocalDistance) {
  const std::vector<double> z = {0.5, 1.0, std::numeric_limits<double>::infinity()};
  EXPECT_DOUBLE_EQ(depth_at_index(0.0, z), 0.5);
  EXPECT_DOUBLE_EQ(depth_at_index(1.0, z), 1.0);
  EXPECT_NEAR(depth_at_index(0.5, z), 1.0 / 1.5, 1e-12);  // halfway between 2 and 1 dioptres
  EXPECT_NEAR(depth_at_index(1.5, z), 2.0, 1e-12);        // halfway between 1 and 0 dioptres
  EXPECT_TRUE(std::isinf(depth_at_index(2.0, z)));
  EXPECT_TRUE(std::isnan(depth_at_index(std::nan(""), z)));
  cv::Mat idx = (cv::Mat_<float>(1, 2) << 0.5f, std::numeric_limits<float>::quiet_NaN());
  const cv::Mat d = index_to_depth(idx, z);
  EXPECT_NEAR(d.at<float>(0, 0), 1.0f / 1.5f, 1e-6f);
  EXPECT_TRUE(std::isnan(d.at<float>(0, 1)));
  EXPECT_THROW(index_to_depth(idx, {0.5, std::nan("")}), PipelineError);
}

TEST(Confidence, LowForFlatCostAndForFilledPixels) {
  ScaleIndexMap m;
  m.cost_best = (cv::Mat_<float>(1, 3) << 0.2f, 1.0f, 0.2f);
  m.cost_mean = (cv::Mat_<float>(1, 3) << 1.0f, 1.0f, 1.0f);
  const cv::Mat kind = (cv::Mat_<unsigned char>(1, 3) << kFillReliable, kFillReliable, kFillNearest);
  const cv::Mat c = confidence_map(m, kind);
  EXPECT_NEAR(c.at<float>(0, 0), 0.8f, 1e-6f);
  EXPECT_NEAR(c.at<float>(0, 1), 0.0f, 1e-6f);
  EXPECT_NEAR(c.at<float>(0, 2), 0.2f, 1e-6f);
  // A second minimum more than 2 frames away as deep as the first (a window across two depths)
  // leaves nothing to choose; a far cost well above the minimum keeps the contrast.
  m.cost_far = (cv::Mat_<float>(1, 3) << 0.2f, std::numeric_limits<float>::infinity(), 0.5f);
  const cv::Mat f = confidence_map(m, kind);
  EXPECT_NEAR(f.at<float>(0, 0), 0.0f, 1e-6f);
  EXPECT_NEAR(f.at<float>(0, 1), 0.0f, 1e-6f);          // no far cost: the mean's, as before
  EXPECT_NEAR(f.at<float>(0, 2), 0.25f * 0.6f, 1e-6f);  // (0.5 − 0.2)/0.5, nearest-filled
}

TEST(Confidence, FillConfidenceIsTheShareRightOfEachFillKind) {
  const cv::Mat kind = (cv::Mat_<unsigned char>(1, 3) << kFillReliable, kFillPlane, kFillNearest);
  const cv::Mat c = fill_confidence(kind);
  EXPECT_EQ(c.at<float>(0, 0), 1.0f);
  EXPECT_EQ(c.at<float>(0, 1), 0.95f);
  EXPECT_EQ(c.at<float>(0, 2), 0.7f);
  EXPECT_THROW(fill_confidence(cv::Mat(1, 3, CV_32F)), PipelineError);
  // The spread over the window then takes a pixel beside a depth jump below 0.5, a surface's own
  // index noise (0.3 frame) does not.
  cv::Mat idx(9, 9, CV_32F, cv::Scalar(4.0f)), conf(9, 9, CV_32F, cv::Scalar(1.0f));
  idx.colRange(5, 9).setTo(8.0f);
  for (int x = 0; x < 9; x += 2) idx.at<float>(0, x) += 0.3f;
  scale_confidence_by_index_spread(conf, idx, 5, 1.5);
  EXPECT_LT(conf.at<float>(4, 4), 0.5f);
  EXPECT_GT(conf.at<float>(0, 0), 0.9f);
}

TEST(Refocus, PlanStepsThroughEveryFrameToTarget) {
  cv::Mat idx(10, 10, CV_32F, cv::Scalar(7.4f));
  const auto up = refocus_plan(idx, 3, 5, 5);
  EXPECT_EQ(up.target_frame, 7);
  EXPECT_EQ(up.frames, (std::vector<int>{3, 4, 5, 6, 7}));
  idx.at<float>(2, 2) = 0.6f;
  const auto down = refocus_plan(idx, 3, 2, 2);
  EXPECT_EQ(down.frames, (std::vector<int>{3, 2, 1}));
  EXPECT_EQ(refocus_plan(idx, 7, 0, 0).frames, (std::vector<int>{7}));
}

TEST(Refocus, UnknownPixelUsesNearestKnownIndex) {
  cv::Mat idx(20, 20, CV_32F, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
  idx.at<float>(10, 14) = 5.0f;
  idx.at<float>(10, 2) = 12.0f;
  EXPECT_EQ(refocus_plan(idx, 0, 10, 10).target_frame, 5);
}

TEST(Refocus, RejectsClickOutsideMap) {
  cv::Mat idx(10, 10, CV_32F, cv::Scalar(1.0f));
  EXPECT_THROW(refocus_plan(idx, 0, 10, 0), PipelineError);
  EXPECT_THROW(refocus_plan(idx, 0, 0, -1), PipelineError);
  EXPECT_THROW(refocus_plan(idx, -1, 0, 0), PipelineError);
  EXPECT_THROW(refocus_plan(cv::Mat(), 0, 0, 0), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
