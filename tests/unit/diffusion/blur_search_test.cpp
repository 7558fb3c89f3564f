#include "psfcam/pipeline/blur_search.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

namespace psfcam::pipeline {
namespace {

// Energy maps E_k(x) = curvature·(k − truth(x))² + offset: a parabola in k, so the three-point
// refinement must land exactly on truth wherever truth lies inside the sampled range.
TEST(HypothesisSearch, RefinesAQuadraticEnergyToItsExactMinimum) {
  const int n = 9;
  const float truths[4] = {0.0f, 2.3f, 4.5f, 6.81f};
  HypothesisSearch search(cv::Size(4, 1), n);
  for (int k = 0; k < n; ++k) {
    cv::Mat e(1, 4, CV_32FC1);
    for (int x = 0; x < 4; ++x) e.at<float>(0, x) = 3.0f * (k - truths[x]) * (k - truths[x]) + 0.5f;
    search.add(e);
  }
  const cv::Mat idx = search.refined_index();
  for (int x = 0; x < 4; ++x) EXPECT_NEAR(idx.at<float>(0, x), truths[x], 1e-4) << x;
  EXPECT_EQ(search.best_index().at<int>(0, 1), 2);
  EXPECT_EQ(search.best_index().at<int>(0, 2), 4);  // tie-break: 4 and 5 are equal, the first wins
  EXPECT_NEAR(search.min_energy().at<float>(0, 0), 0.5f, 1e-6);
  EXPECT_EQ(search.at_range_end().at<uchar>(0, 0), 255);
  EXPECT_EQ(search.at_range_end().at<uchar>(0, 1), 0);
}

TEST(HypothesisSearch, ConfidenceSeparatesASharpMinimumFromAFlatCurve) {
  const int n = 10;
  HypothesisSearch search(cv::Size(2, 1), n);
  for (int k = 0; k < n; ++k) {
    cv::Mat e(1, 2, CV_32FC1);
    e.at<float>(0, 0) = (k == 6) ? 0.01f : 1.0f;        // one hypothesis explains the data
    e.at<float>(0, 1) = 1.0f + 0.001f * ((k * 7) % 3);  // textureless: all alike
    search.add(e);
  }
  const cv::Mat c = search.confidence(0.0);
  EXPECT_GT(c.at<float>(0, 0), 0.85f);
  EXPECT_LT(c.at<float>(0, 1), 0.01f);
  // a noise floor comparable to the energies lowers the confidence of the same curve
  EXPECT_LT(search.confidence(10.0).at<float>(0, 0), 0.1f);
}

TEST(HypothesisSearch, NaNEnergiesNeverWinAndAllNaNGivesUnknown) {
  HypothesisSearch search(cv::Size(2, 1), 3);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  for (int k = 0; k < 3; ++k) {
    cv::Mat e(1, 2, CV_32FC1);
    e.at<float>(0, 0) = (k == 1) ? nan : static_cast<float>(k);
    e.at<float>(0, 1) = nan;
    search.add(e);
  }
  EXPECT_EQ(search.best_index().at<int>(0, 0), 0);
  EXPECT_EQ(search.best_index().at<int>(0, 1), -1);
  EXPECT_TRUE(std::isnan(search.refined_index().at<float>(0, 1)));
  EXPECT_EQ(search.confidence(0.0).at<float>(0, 1), 0.0f);
  EXPECT_THROW(search.add(cv::Mat(1, 2, CV_32FC1, cv::Scalar(0))), std::logic_error);
}

TEST(IndexToValue, InterpolatesBetweenSamples) {
  const std::vector<double> values = linear_samples(2.0, 6.0, 5);
  ASSERT_EQ(values.size(), 5u);
  EXPECT_DOUBLE_EQ(values[4], 6.0);
  cv::Mat idx = (cv::Mat_<float>(1, 4) << 0.0f, 1.5f, 4.0f, std::numeric_limits<float>::quiet_NaN());
  const cv::Mat v = index_to_value(idx, values);
  EXPECT_FLOAT_EQ(v.at<float>(0, 0), 2.0f);
  EXPECT_FLOAT_EQ(v.at<float>(0, 1), 3.5f);
  EXPECT_FLOAT_EQ(v.at<float>(0, 2), 6.0f);
  EXPECT_TRUE(std::isnan(v.at<float>(0, 3)));
}

TEST(AggregateLocal, IsABoxMean) {
  cv::Mat r(9, 9, CV_32FC1, cv::Scalar(0));
  r.at<float>(4, 4) = 9.0f;
  cv::Mat e;
  aggregate_local(r, e, 1);
  EXPECT_FLOAT_EQ(e.at<float>(3, 3), 1.0f);
  EXPECT_FLOAT_EQ(e.at<float>(2, 2), 0.0f);
}

}  // namespace
}  // namespace psfcam::pipeline
