#include "psfcam/pipeline/coded/pair_dfd.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"
#include "psfcam/pipeline/report.hpp"
#include "psfcam/sim/simulate.hpp"
#include "synthetic_images.hpp"

using namespace psfcam::pipeline::coded;
using psfcam::pipeline::PipelineError;
namespace optics = psfcam::optics;

namespace {

cv::Mat texture(int rows, int cols, int seed) { return psfcam::testing::octave_texture(rows, cols, seed); }

cv::Mat blur(const cv::Mat& sharp, const cv::Mat& psf, double sigma, int seed) {
  return psfcam::testing::convolve_with_noise(sharp, psf, sigma, seed);
}

double median_inner(const cv::Mat& m, int border) { return psfcam::testing::median_inner(m, border); }

}  // namespace

TEST(CubicMinimum, FindsTheMinimumOfAnExactCubic) {
  // w = (x − 2.3)² (x + 4) has its local minimum at x = 2.3.
  const double x[5] = {0, 1, 2, 3, 4};
  double w[5];
  for (int i = 0; i < 5; ++i) w[i] = (x[i] - 2.3) * (x[i] - 2.3) * (x[i] + 4);
  EXPECT_NEAR(cubic_minimum(x, w, 5, 1, 3), 2.3, 1e-6);
}

TEST(PairDfd, RecoversThePlaneBlurWithSubSamplePrecision) {
  // A fronto-parallel plane at blur 7.4 px through a coded pair; hypotheses 2..12 px every 1 px.
  // Median of the refined map within 0.3 px (sub-sample: half the coarse spacing is 0.5 px).
  const cv::Mat sharp = texture(112, 112, 1);
  const cv::Mat ta = optics::levin2007_transmittance();
  cv::Mat tb;
  cv::flip(optics::levin2007_transmittance(), tb, 1);
  const double b = 7.4;
  const cv::Mat ia = blur(sharp, pattern_psf(ta, b), 0.003, 2),
                ib = blur(sharp, pattern_psf(tb, b), 0.003, 3);
  PairDfdSettings s;
  s.sigma1 = s.sigma2 = 0.003;
  s.value_min = 2;
  s.value_max = 12;
  s.fine_step = 1.0;  // no fine pass: test the cubic refinement alone
  s.register_pair = false;
  const PairDfdResult r = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  EXPECT_NEAR(median_inner(r.value, 12), b, 0.3);
  EXPECT_EQ(r.hypotheses.size(), 11u);
  // all-in-focus closer to the sharp image than either input
  const cv::Rect in(12, 12, 88, 88);
  EXPECT_LT(cv::norm(r.allfocus(in), sharp(in)), cv::norm(ia(in), sharp(in)));
  EXPECT_GT(cv::mean(r.confidence)[0], 0.05);
}

TEST(PairDfd, RegistrationUndoesTheShiftOfSwappingApertures) {
  const cv::Mat sharp = texture(128, 128, 4);
  const cv::Mat ta = optics::circular_transmittance(33), tb = optics::circular_transmittance(33, 1 / 1.5);
  const double b = 8.0;
  cv::Mat ia = blur(sharp, pattern_psf(ta, b), 0.002, 5), ib = blur(sharp, pattern_psf(tb, b), 0.002, 6);
  const cv::Mat shift = (cv::Mat_<float>(2, 3) << 1, 0, 3.0, 0, 1, -2.0);
  cv::warpAffine(ib, ib, shift, ib.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  PairDfdSettings s;
  s.sigma1 = 0.002;
  s.sigma2 = 0.003;
  s.value_min = 3;
  s.value_max = 13;
  const PairDfdResult r = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  EXPECT_NEAR(r.affine.at<float>(0, 2), 3.0, 0.5);
  EXPECT_NEAR(r.affine.at<float>(1, 2), -2.0, 0.5);
  EXPECT_NEAR(median_inner(r.value, 16), b, 0.5);
}

TEST(PairDfd, CoarseToFineAddsHypothesesOnlyWhereChosen) {
  const cv::Mat sharp = texture(96, 96, 7);
  const cv::Mat ta = optics::levin2007_transmittance();
  cv::Mat tb;
  cv::flip(ta, tb, 0);
  const cv::Mat ia = blur(sharp, pattern_psf(ta, 6.0), 0.002, 8),
                ib = blur(sharp, pattern_psf(tb, 6.0), 0.002, 9);
  PairDfdSettings s;
  s.sigma1 = s.sigma2 = 0.002;
  s.value_min = 1;
  s.value_max = 15;
  s.coarse_step = 2.0;
  s.fine_step = 1.0;
  s.register_pair = false;
  const PairDfdResult r = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  EXPECT_LT(r.hypotheses.size(), 15u);  // a uniform 1 px grid would need 15
  // the cubic over unevenly spaced hypotheses is biased by up to about half a fine step
  EXPECT_NEAR(median_inner(r.value, 12), 6.0, 0.6);
}

// The two-focal-planes map against the simulator's own blur of both frames, for a moving sensor and
// a moving lens (whose travel changes the object distance between the frames: ignoring it is
// 0.106 px wrong at 0.8 m). Exact but for float rounding of the stored blur maps.
TEST(PairDfd, TwoFocusBlurMapMatchesTheSimulatedBlurOfBothFrames) {
  for (const char* mechanism : {"sensor", "lens"}) {
    nlohmann::json rig = psfcam::sim::load_rig("sim-lcos");
    rig["optics"]["f_number"] = 7.25;
    rig["focus"]["mechanism"] = mechanism;
    const auto s = psfcam::sim::simulate(
        "staircase", "coded_pair", rig,
        {{"width", 96}, {"height", 32}, {"noise", "none"}, {"baseline", "two_focal_planes"}});
    const double fa = s.meta["frames"][0]["focus_distance_m"], fb = s.meta["frames"][1]["focus_distance_m"];
    EXPECT_NEAR(fa, 0.8, 1e-3);
    EXPECT_NEAR(fb, 1.8, 1e-3);
    const bool lens_moves = std::string(mechanism) == "lens";
    const BlurMap map = two_focus_blur_map(50.0, 7.25, 10.0, fa, fb, lens_moves);
    double worst = 0;
    for (int y = 0; y < s.blur_px[0].rows; ++y)
      for (int x = 0; x < s.blur_px[0].cols; ++x) {
        const auto [b1, b2] = map(s.blur_px[0].at<float>(y, x));
        EXPECT_EQ(b1, s.blur_px[0].at<float>(y, x));
        worst = std::max(worst, std::abs(b2 - s.blur_px[1].at<float>(y, x)));
      }
    EXPECT_LT(worst, 1e-3) << mechanism;
    // the scene spans 0 … 25.5 px in A and −24.6 … 0 px in B
    double lo, hi;
    cv::minMaxLoc(s.blur_px[1], &lo, &hi);
    EXPECT_NEAR(lo, -24.6, 0.3);
  }
  try {
    two_focus_blur_map(50.0, 0.0, 10.0, 0.8, 1.8);
    ADD_FAILURE() << "an f-number of 0 was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "rig.optics");
  }
}

// The confidence's flatness term: a pair whose left half is at blur 4 px and right half at 10 px
// (each image spliced at column 64 from the whole frame blurred at either blur). The term changes
// no blur; every pixel's confidence is the cost margin × exp(−var/2²), var the refined blur's
// variance over the 21 px window (computed here in double precision from the run without the term);
// on either side, away from the step, the window holds one blur and keeps at least nine tenths of
// the margin, and in every row some pixel between the sides, whose window holds both blurs about
// equally (var ≈ 9 px²), keeps under a fifth.
TEST(PairDfd, ConfidenceFallsWhereTheWindowStraddlesADepthStep) {
  const cv::Mat sharp = texture(96, 128, 11);
  const cv::Mat ta = optics::levin2007_transmittance();
  cv::Mat tb;
  cv::flip(ta, tb, 1);
  const cv::Rect right(64, 0, 64, 96);
  auto spliced = [&](const cv::Mat& t, int seed) {
    cv::Mat out = blur(sharp, pattern_psf(t, 4.0), 0.002, seed);
    blur(sharp, pattern_psf(t, 10.0), 0.002, seed + 1)(right).copyTo(out(right));
    return out;
  };
  const cv::Mat ia = spliced(ta, 12), ib = spliced(tb, 14);
  PairDfdSettings s;
  s.sigma1 = s.sigma2 = 0.002;
  s.value_min = 2;
  s.value_max = 12;
  s.register_pair = false;
  PairDfdSettings without = s;
  without.confidence_spread = 1e6;  // exp(−var/10¹²): the bare margin
  const PairDfdResult r = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  const PairDfdResult m = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), without);
  ASSERT_EQ(cv::norm(r.value, m.value, cv::NORM_INF), 0.0);
  const int half = s.window_px / 2;
  std::vector<double> left_kept, right_kept, step_kept;
  std::vector<double> row_least(ia.rows, 1.0);  // per row, the least kept share between the sides
  for (int y = half; y < ia.rows - half; ++y) {
    for (int x = half; x < ia.cols - half; ++x) {
      double sum = 0, sum_sq = 0;
      for (int dy = -half; dy <= half; ++dy)
        for (int dx = -half; dx <= half; ++dx) {
          const double v = m.value.at<float>(y + dy, x + dx);
          sum += v, sum_sq += v * v;
        }
      const double n = s.window_px * s.window_px, var = std::max(0.0, sum_sq / n - (sum / n) * (sum / n));
      const double margin = m.confidence.at<float>(y, x);
      ASSERT_NEAR(r.confidence.at<float>(y, x), margin * std::exp(-var / 4.0), 2e-3) << x << "," << y;
      const double kept = std::exp(-var / 4.0);
      if (x + half < 60)
        left_kept.push_back(kept);
      else if (x - half > 68)
        right_kept.push_back(kept);
      else
        row_least[y] = std::min(row_least[y], kept);
    }
    step_kept.push_back(row_least[y]);
  }
  auto median = [](std::vector<double> v) {
    std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
    return v[v.size() / 2];
  };
  EXPECT_NEAR(median_inner(m.value(cv::Rect(10, 10, 40, 76)), 0), 4.0, 0.5);
  EXPECT_NEAR(median_inner(m.value(cv::Rect(78, 10, 40, 76)), 0), 10.0, 0.5);
  EXPECT_GT(median(left_kept), 0.9);
  EXPECT_GT(median(right_kept), 0.9);
  EXPECT_LT(median(step_kept), 0.2);
}

TEST(PairDfd, RejectsMismatchedImages) {
  PairDfdSettings s;
  try {
    pair_dfd(cv::Mat(10, 10, CV_32FC1), cv::Mat(12, 10, CV_32FC1), cv::Mat(), cv::Mat(),
             same_focus_blur_map(), s);
    ADD_FAILURE() << "images of two sizes were accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "frames");
  }
  s.window_px = 4;
  try {
    pair_dfd(cv::Mat(10, 10, CV_32FC1), cv::Mat(10, 10, CV_32FC1), cv::Mat(), cv::Mat(),
             same_focus_blur_map(), s);
    ADD_FAILURE() << "an even window was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.window_px");
  }
}
