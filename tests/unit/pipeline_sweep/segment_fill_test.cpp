#include "psfcam/pipeline/sweep/segment_fill.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_stack.hpp"

namespace psfcam::pipeline::sweep {
namespace {
using namespace testing;

const float kNaN = std::numeric_limits<float>::quiet_NaN();

Segmentation two_segments(cv::Size size, int split_x) {
  Segmentation s;
  s.labels = cv::Mat(size, CV_32S, cv::Scalar(0));
  s.labels.colRange(split_x, size.width).setTo(1);
  s.count = 2;
  return s;
}

TEST(SegmentFill, PlaneFitRecoversTiltedSurfaceInsideSegment) {
  const cv::Size size(60, 40);
  cv::Mat truth(size, CV_32F), reliable(size, CV_32F, cv::Scalar(kNaN));
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x) truth.at<float>(y, x) = 3.0f + 0.05f * x + 0.1f * y;
  cv::RNG rng(1);
  for (int i = 0; i < 40; ++i) {  // sparse reliable samples
    const int x = rng.uniform(0, size.width), y = rng.uniform(0, size.height);
    reliable.at<float>(y, x) = truth.at<float>(y, x);
  }
  Segmentation seg;
  seg.labels = cv::Mat(size, CV_32S, cv::Scalar(0));
  seg.count = 1;
  const auto r = fill_index_holes(reliable, seg, 10);
  // Exact plane data: the fit reproduces it up to float rounding, except where the clamp to the
  // observed index range cuts off extrapolation towards the corners (≤ the plane's own spread).
  const double ok = fraction_within(r.index, truth, 1e-3);
  EXPECT_GT(ok, 0.8);
  EXPECT_GT(cv::countNonZero(r.fill_kind == kFillPlane), 0);
}

TEST(SegmentFill, NearestFillNeverAveragesAcrossDepthEdge) {
  // Two segments with only a few reliable pixels each (< m): the holes take one of the two
  // indices, never anything in between.
  const cv::Size size(40, 20);
  cv::Mat reliable(size, CV_32F, cv::Scalar(kNaN));
  reliable.at<float>(10, 5) = 2.0f;
  reliable.at<float>(3, 12) = 2.0f;
  reliable.at<float>(10, 30) = 9.0f;
  const auto r = fill_index_holes(reliable, two_segments(size, 20), 10);
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x) {
      const float v = r.index.at<float>(y, x);
      ASSERT_TRUE(v == 2.0f || v == 9.0f) << x << "," << y << " = " << v;
    }
  EXPECT_EQ(r.index.at<float>(10, 0), 2.0f);
  EXPECT_EQ(r.index.at<float>(10, 39), 9.0f);
  EXPECT_EQ(r.index.at<float>(0, 14), 2.0f);  // nearest is the (12, 3) sample
  EXPECT_EQ(r.fill_kind.at<unsigned char>(10, 0), kFillNearest);
  EXPECT_EQ(r.fill_kind.at<unsigned char>(10, 5), kFillReliable);
}

TEST(SegmentFill, PlaneIgnoresOutlierIndices) {
  const cv::Size size(30, 30);
  cv::Mat reliable(size, CV_32F, cv::Scalar(kNaN));
  for (int y = 0; y < size.height; y += 3)
    for (int x = 0; x < size.width; x += 3) reliable.at<float>(y, x) = 6.0f;
  reliable.at<float>(0, 0) = 18.0f;  // one wrong index
  reliable.at<float>(3, 0) = 17.0f;
  Segmentation seg;
  seg.labels = cv::Mat(size, CV_32S, cv::Scalar(0));
  seg.count = 1;
  const auto r = fill_index_holes(reliable, seg, 10);
  // Holes away from the two outliers take the plane (6), not a plane tilted towards 17–18.
  EXPECT_NEAR(r.index.at<float>(10, 1), 6.0f, 0.05f);
  EXPECT_NEAR(r.index.at<float>(20, 20), 6.0f, 0.05f);
  EXPECT_NEAR(r.index.at<float>(28, 28), 6.0f, 0.05f);
  EXPECT_EQ(r.fill_kind.at<unsigned char>(20, 20), kFillPlane);
}

TEST(SegmentFill, OversegmentationFollowsIntensityEdges) {
  cv::Mat img(64, 64, CV_32F, cv::Scalar(0.2));
  img.colRange(32, 64).setTo(0.8);
  SegmentationParams p;
  p.downscale = 1;
  const auto s = oversegment(img, p);
  EXPECT_GE(s.count, 2);
  EXPECT_NE(s.labels.at<int>(30, 10), s.labels.at<int>(30, 50));
  EXPECT_EQ(s.labels.at<int>(5, 5), s.labels.at<int>(60, 25));
}

// The sweep starts the over-segmentation before its index maps and collects it after: the graph
// on a thread of its own (beside) or in get() gives the labels oversegment() gives, at the
// defaults (downscale 2: the labels scaled back) and at full size; bad parameters throw at the
// start, naming the field; one never collected (a stack without holes) is destroyed safely.
TEST(SegmentFill, OversegmentationStartedEarlyEqualsTheDirectOne) {
  cv::Mat img(203, 317, CV_32F);
  cv::RNG rng(5);
  rng.fill(img, cv::RNG::UNIFORM, 0.0, 1.0);
  cv::GaussianBlur(img, img, cv::Size(0, 0), 3.0);
  for (int downscale : {2, 1}) {
    SegmentationParams p;
    p.downscale = downscale;
    const Segmentation direct = oversegment(img, p);
    ASSERT_GT(direct.count, 10);
    for (bool beside : {true, false}) {
      OversegmentLater later(img, p, beside);
      const Segmentation s = later.get();
      EXPECT_EQ(s.count, direct.count) << "beside " << beside << " downscale " << downscale;
      ASSERT_EQ(s.labels.size(), img.size());
      EXPECT_EQ(cv::countNonZero(s.labels != direct.labels), 0) << "beside " << beside;
      EXPECT_EQ(s.report.model.contains("graph"), beside);
      EXPECT_GT(s.report.metrics.value("graph_ms", -1.0), 0.0);
    }
  }
  SegmentationParams bad;
  bad.downscale = 3;
  try {
    OversegmentLater later(img, bad, true);
    FAIL() << "seg_downscale 3 was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.seg_downscale");
  }
  { OversegmentLater uncollected(img, SegmentationParams{}, true); }
}

TEST(SegmentFill, RejectsTooSmallM) {
  cv::Mat reliable(4, 4, CV_32F, cv::Scalar(1));
  EXPECT_THROW(fill_index_holes(reliable, two_segments({4, 4}, 2), 2), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
