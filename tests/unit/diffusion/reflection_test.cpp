#include <gtest/gtest.h>

#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_pair.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

// A grey pair gives one equation: with no veil the gain is the ratio of the means. Diffusion keeps
// the mean up to what crosses the frame edge (reflect-padded here), so 0.5 % is generous.
TEST(Reflection, GreyPairGivesTheGainFromTheMeans) {
  const cv::Mat clear = test::random_texture(cv::Size(256, 192), 21);
  cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(false, 3.0)) * 0.85;
  test::add_noise(diffused, 0.003, 1);
  const ReflectionModel m = estimate_reflection(clear, diffused);
  EXPECT_EQ(m.method, "mean_ratio");
  EXPECT_NEAR(m.a, 0.85, 0.85 * 0.005);
  EXPECT_EQ(m.b, 0.0);
  const cv::Mat corrected = remove_reflection(diffused, m);
  EXPECT_NEAR(cv::mean(corrected)[0], cv::mean(clear)[0], 0.002);
  // a veil measured elsewhere is honoured
  const ReflectionModel g = estimate_reflection(clear, cv::Mat(diffused + 0.05), 0.05);
  EXPECT_EQ(g.method, "mean_ratio_given_b");
  EXPECT_NEAR(g.a, 0.85, 0.85 * 0.005);
}

// Colour: three channel means, one a and one b shared by them (§5.3.1).
TEST(Reflection, SharesAAndBAcrossColourChannels) {
  std::vector<cv::Mat> ch;
  for (int c = 0; c < 3; ++c)
    ch.push_back(test::random_texture(cv::Size(256, 192), 30 + c) * (0.6 + 0.2 * c));
  cv::Mat clear;
  cv::merge(ch, clear);
  cv::Mat diffused =
      test::convolve(clear, test::shared_diffusion_kernel(false, 2.0)) * 0.9 + cv::Scalar::all(0.03);
  const ReflectionModel m = estimate_reflection(clear, diffused);
  EXPECT_EQ(m.method, "channel_means");
  EXPECT_NEAR(m.a, 0.9, 0.005);
  EXPECT_NEAR(m.b, 0.03, 0.003);
}

TEST(Reflection, RejectsMismatchedImages) {
  EXPECT_THROW(estimate_reflection(cv::Mat(8, 8, CV_32FC1), cv::Mat(8, 9, CV_32FC1)), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::diffusion
