#include "psfcam/pipeline/sweep/edge_refine.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <limits>

#include "psfcam/pipeline/session_runner.hpp"
#include "synthetic_stack.hpp"

namespace psfcam::pipeline::sweep {
namespace {

using testing::render_stack;
using testing::staircase_index;

const cv::Size kSize(96, 64);
constexpr int kFrames = 16;
constexpr float kNear = 3.0f, kFar = 12.0f;  // the two halves' in-focus frames
constexpr int kEdge = 48;                    // first column of the far half

// Two fronto-parallel halves, in focus at frames 3 (left) and 12 (right).
testing::SyntheticStack two_depths() {
  return render_stack(testing::one_over_f_texture(kSize, 301), staircase_index(kSize, 2, kNear, kFar),
                      kFrames, 0.7, 0.002, 7);
}

// The error eq 6.16 makes at a depth edge: the near side's index spread `spread` px over the far
// side.
cv::Mat fattened(const cv::Mat& truth, int spread) {
  cv::Mat e = truth.clone();
  e.colRange(kEdge, kEdge + spread).setTo(kNear);
  return e;
}

// The field a PipelineError from `call` names ("no error" when it throws none).
template <typename Call>
std::string field_named(const Call& call) {
  try {
    call();
  } catch (const PipelineError& e) {
    return e.field();
  }
  return "no error";
}

int count_within(const cv::Mat& a, const cv::Mat& b, cv::Range cols, float tol) {
  int n = 0;
  for (int y = 0; y < a.rows; ++y)
    for (int x = cols.start; x < cols.end; ++x) n += std::abs(a.at<float>(y, x) - b.at<float>(y, x)) <= tol;
  return n;
}

TEST(EdgeRefine, GivesBackTheFarSideItsIndexAtADepthEdge) {
  const auto s = two_depths();
  const cv::Mat spread = fattened(s.true_index, 4);
  const EdgeRefineResult r = refine_depth_edges(s.frames, spread, EdgeRefineParams{});
  // The four spread columns: before, none is within ±1 of the truth; after, nearly all are (the
  // column next to the edge sees the near side's sharp edge in its σ = 2 px window, so it may stay).
  const cv::Range band(kEdge, kEdge + 4);
  EXPECT_EQ(count_within(spread, s.true_index, band, 1.0f), 0);
  EXPECT_GE(count_within(r.index, s.true_index, band, 1.0f), 3 * kSize.height);
  // Away from the edge (more than the radius) nothing changes.
  const cv::Range left(0, kEdge - 6), right(kEdge + 10, kSize.width);
  EXPECT_EQ(count_within(r.index, spread, left, 0.0f), left.size() * kSize.height);
  EXPECT_EQ(count_within(r.index, spread, right, 0.0f), right.size() * kSize.height);
  EXPECT_GT(r.report.metrics["changed_fraction"].get<double>(), 0.0);
  EXPECT_GT(r.report.metrics["edge_fraction"].get<double>(),
            r.report.metrics["changed_fraction"].get<double>());
}

TEST(EdgeRefine, KeepsACorrectEdgeAndLeavesNaNAlone) {
  const auto s = two_depths();
  cv::Mat index = s.true_index.clone();
  index.at<float>(10, kEdge + 2) = std::numeric_limits<float>::quiet_NaN();
  const EdgeRefineResult r = refine_depth_edges(s.frames, index, EdgeRefineParams{});
  EXPECT_TRUE(std::isnan(r.index.at<float>(10, kEdge + 2)));
  // The measure's σ = 2 px window reaches across the edge, so pixels up to 2 px from it may take
  // the other side's index (43 of 64 rows' worth here, on this stack without occlusion); none
  // farther away does.
  int changed = 0;
  for (int y = 0; y < kSize.height; ++y)
    for (int x = 0; x < kSize.width; ++x) {
      const float a = r.index.at<float>(y, x), b = index.at<float>(y, x);
      if (!(std::isnan(a) && std::isnan(b)) && a != b) {
        ++changed;
        EXPECT_NEAR(x, kEdge, 2) << "at y " << y;
      }
    }
  EXPECT_LE(changed, kSize.height);
}

TEST(EdgeRefine, RadiusZeroIsOffAndBadParametersNameTheirKey) {
  const auto s = two_depths();
  const cv::Mat spread = fattened(s.true_index, 4);
  EdgeRefineParams off;
  off.radius = 0;
  const EdgeRefineResult r = refine_depth_edges(s.frames, spread, off);
  EXPECT_EQ(cv::norm(r.index, spread, cv::NORM_INF), 0.0);
  EXPECT_TRUE(r.report.model["off"].get<bool>());
  const auto field_of = [&](const EdgeRefineParams& p) {
    return field_named([&] { refine_depth_edges(s.frames, spread, p); });
  };
  EdgeRefineParams p;
  p.radius = -1;
  EXPECT_EQ(field_of(p), "params.edge_refine");
  p = {};
  p.sigma = 0.0;
  EXPECT_EQ(field_of(p), "params.edge_refine_sigma");
  p = {};
  p.min_range = -1.0;
  EXPECT_EQ(field_of(p), "params.edge_refine_range");
  std::vector<cv::Mat> wrong_size = {cv::Mat(8, 8, CV_32F, cv::Scalar(0))};
  EXPECT_THROW(refine_depth_edges(wrong_size, spread, EdgeRefineParams{}), PipelineError);
}

// The halo scene's case: a bright, strongly textured near half (frame 3) beside a dark, weakly
// textured far half (frame 12; contrast 1/8 of the near half's, 3–4× the noise in |Laplacian|).
testing::SyntheticStack bright_beside_dark() {
  cv::Mat texture = testing::one_over_f_texture(kSize, 302);
  cv::Mat sharp(kSize, CV_32F);
  for (int y = 0; y < kSize.height; ++y)
    for (int x = 0; x < kSize.width; ++x) {
      const float t = texture.at<float>(y, x) - 0.5f;
      sharp.at<float>(y, x) = x < kEdge ? 0.55f + t : 0.1f + t / 8.0f;
    }
  return render_stack(sharp, staircase_index(kSize, 2, kNear, kFar), kFrames, 0.7, 0.002, 8);
}

TEST(EdgeLocal, TakesBackTheRingABrightNeighbourLeavesOnAWeakBackground) {
  const auto s = bright_beside_dark();
  const cv::Mat spread = fattened(s.true_index, 9);
  const EdgeRefineResult dog = refine_depth_edges(s.frames, spread, EdgeRefineParams{});
  const EdgeRefineResult local = refine_local_edges(s.frames, dog.index, EdgeRefineParams{}, 0.002);
  const cv::Range ring(kEdge + 2, kEdge + 9);
  const int ring_px = ring.size() * kSize.height;
  const int after_dog = count_within(dog.index, s.true_index, ring, 1.0f);
  const int after_local = count_within(local.index, s.true_index, ring, 1.0f);
  std::printf("ring %d px: right after the DoG pass %d, after the local pass %d; passes %d\n", ring_px,
              after_dog, after_local, local.report.metrics["passes_run"].get<int>());
  EXPECT_LT(after_dog, ring_px / 2);  // the bright side's edge outweighs the far side's texture
  EXPECT_GE(after_local, ring_px * 9 / 10);
  // The near half keeps its index, and so does the far half beyond the ring.
  const cv::Range near(0, kEdge - 1), far(kEdge + 10, kSize.width);
  EXPECT_EQ(count_within(local.index, s.true_index, near, 0.0f), near.size() * kSize.height);
  EXPECT_EQ(count_within(local.index, s.true_index, far, 0.0f), far.size() * kSize.height);
}

TEST(EdgeLocal, TheWidePassTakesBackABorrowedRingAndKeepsARightEdge) {
  const auto s = bright_beside_dark();
  // A ring within the window's reach of the bright side (farther out nothing is borrowed: the
  // window no longer holds the bright side's texture).
  const cv::Mat spread = fattened(s.true_index, 5);
  const EdgeRefineResult wide = refine_local_edges(s.frames, spread, EdgeRefineParams{}, 0.002, true);
  EXPECT_EQ(wide.report.name, "edge_local_wide");
  const cv::Range ring(kEdge + 1, kEdge + 5);
  const int ring_px = ring.size() * kSize.height;
  EXPECT_EQ(count_within(spread, s.true_index, ring, 1.0f), 0);
  const int after = count_within(wide.index, s.true_index, ring, 1.0f);
  // Two equally textured halves with the right index: where a pixel's own frame is blurred on its
  // side of the edge, the other side fills its window, but the window's mean stays within
  // wide_context × the measure, so few own indices count as borrowed.
  const auto t = two_depths();
  const EdgeRefineResult kept = refine_local_edges(t.frames, t.true_index, EdgeRefineParams{}, 0.002, true);
  std::printf("ring %d px: %d right after the wide pass; right edge: changed %.4f (zone %.4f)\n", ring_px,
              after, kept.report.metrics["changed_fraction"].get<double>(),
              kept.report.metrics["edge_fraction"].get<double>());
  EXPECT_GE(after, ring_px * 9 / 10);
  EXPECT_GE(testing::fraction_within(kept.index, t.true_index, 1.0), 0.99);
}

TEST(EdgeLocal, LeavesARightIndexAloneWhereTheTextureIsNearNoise) {
  // Two depths of a texture at 1.5 × the noise: the local measure is mostly noise, and a right
  // index must not move by it.
  cv::Mat sharp = testing::one_over_f_texture(kSize, 303);
  sharp = 0.5 + (sharp - 0.5) * 0.03;
  constexpr double kNoise = 0.01;
  const auto s = render_stack(sharp, staircase_index(kSize, 2, kNear, kFar), kFrames, 0.7, kNoise, 9);
  const EdgeRefineResult guarded = refine_local_edges(s.frames, s.true_index, EdgeRefineParams{}, kNoise);
  const EdgeRefineResult blind = refine_local_edges(s.frames, s.true_index, EdgeRefineParams{}, 0.0);
  const double zone = guarded.report.metrics["edge_fraction"].get<double>();
  std::printf("zone %.3f, changed with the noise margin %.4f, without %.4f\n", zone,
              guarded.report.metrics["changed_fraction"].get<double>(),
              blind.report.metrics["changed_fraction"].get<double>());
  EXPECT_GT(zone, 0.1);
  EXPECT_GT(blind.report.metrics["changed_fraction"].get<double>(), 0.1 * zone);
  EXPECT_LT(guarded.report.metrics["changed_fraction"].get<double>(), 0.02 * zone);
  EXPECT_GT(guarded.report.model["measure_deviation"].get<double>(), 0.0);
}

TEST(EdgeLocal, ZeroPassesIsOffAndBadParametersNameTheirKey) {
  const auto s = two_depths();
  const cv::Mat spread = fattened(s.true_index, 4);
  EdgeRefineParams off;
  off.local_passes = 0;
  const EdgeRefineResult r = refine_local_edges(s.frames, spread, off, 0.002);
  EXPECT_EQ(cv::norm(r.index, spread, cv::NORM_INF), 0.0);
  EXPECT_TRUE(r.report.model["off"].get<bool>());
  const auto field_of = [&](const EdgeRefineParams& p) {
    return field_named([&] { refine_local_edges(s.frames, spread, p, 0.002); });
  };
  EdgeRefineParams p;
  p.local_passes = -1;
  EXPECT_EQ(field_of(p), "params.edge_local");
  p = {};
  p.local_z = -0.5;
  EXPECT_EQ(field_of(p), "params.edge_local_z");
  p = {};
  p.local_context = 0.0;
  EXPECT_EQ(field_of(p), "params.edge_local_context");
  p = {};
  p.wide_passes = -2;
  EXPECT_EQ(field_of(p), "params.edge_local_wide");
  p = {};
  p.wide_context = -1.0;
  EXPECT_EQ(field_of(p), "params.edge_local_wide_context");
  off = {};
  off.wide_passes = 0;
  EXPECT_TRUE(refine_local_edges(s.frames, spread, off, 0.002, true).report.model["off"].get<bool>());
}

TEST(EdgeLocal, LeavesNaNAloneAndCopesWithAllNaNAndImagesSmallerThanTheWindow) {
  const auto s = two_depths();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  // Scattered NaN (every 7th pixel) inside a spread edge: NaN stays NaN, numbers stay numbers.
  cv::Mat spread = fattened(s.true_index, 4);
  for (int y = 0; y < kSize.height; ++y)
    for (int x = (y % 7); x < kSize.width; x += 7) spread.at<float>(y, x) = nan;
  for (const bool wide : {false, true}) {
    const EdgeRefineResult r = refine_local_edges(s.frames, spread, EdgeRefineParams{}, 0.002, wide);
    for (int y = 0; y < kSize.height; ++y)
      for (int x = 0; x < kSize.width; ++x)
        ASSERT_EQ(std::isnan(r.index.at<float>(y, x)), std::isnan(spread.at<float>(y, x))) << x << "," << y;
  }
  // All NaN: nothing to refine.
  const cv::Mat none(kSize, CV_32F, cv::Scalar(nan));
  const EdgeRefineResult empty = refine_local_edges(s.frames, none, EdgeRefineParams{}, 0.002);
  EXPECT_EQ(cv::countNonZero(empty.index == empty.index), 0);
  EXPECT_EQ(empty.report.metrics["edge_fraction"].get<double>(), 0.0);
  // A 4×3 stack against the 11×11 window: runs, and every index stays in the frames' range.
  std::vector<cv::Mat> tiny;
  for (int i = 0; i < 4; ++i)
    tiny.push_back(s.frames[static_cast<std::size_t>(i * 4)](cv::Rect(40, 20, 4, 3)).clone());
  cv::Mat small = (cv::Mat_<float>(3, 4) << 0, 0, 3, 3, 0, 0, 3, 3, 0, 3, 3, 3);
  for (const bool wide : {false, true}) {
    const EdgeRefineResult r = refine_local_edges(tiny, small, EdgeRefineParams{}, 0.002, wide);
    double lo = 0, hi = 0;
    cv::minMaxLoc(r.index, &lo, &hi);
    EXPECT_GE(lo, 0.0);
    EXPECT_LE(hi, 3.0);
  }
}

TEST(FillRefine, AHoleFilledFromAcrossTheEdgeTakesItsOwnSidesIndex) {
  const auto s = two_depths();
  // Reliable indices only in the left third and in a band on the right; the fill gave the hole
  // columns 40..69 the near side's value (as a nearest fill from the left would).
  const float nan = std::numeric_limits<float>::quiet_NaN();
  cv::Mat reliable = s.true_index.clone();
  reliable.colRange(40, 70).setTo(nan);
  cv::Mat filled = reliable.clone();
  filled.colRange(40, 70).setTo(kNear);
  const EdgeRefineResult r = refine_filled(s.frames, filled, reliable, 4.0);
  // Columns 40..47 are near (their fill was right), 48..69 far (the band to the right is their
  // nearest reliable index in x). Within 4 px of the edge the σ = 4 px window sees both sides.
  EXPECT_GE(count_within(r.index, s.true_index, cv::Range(40, 44), 1.0f), 4 * kSize.height * 9 / 10);
  EXPECT_EQ(count_within(filled, s.true_index, cv::Range(52, 70), 1.0f), 0);
  EXPECT_GE(count_within(r.index, s.true_index, cv::Range(52, 70), 1.0f), 18 * kSize.height * 9 / 10);
  // Reliable pixels are not touched.
  EXPECT_EQ(count_within(r.index, reliable, cv::Range(0, 40), 0.0f), 40 * kSize.height);
  EXPECT_EQ(count_within(r.index, reliable, cv::Range(70, kSize.width), 0.0f),
            (kSize.width - 70) * kSize.height);
  EXPECT_NEAR(r.report.metrics["filled_fraction"].get<double>(), 30.0 / kSize.width, 1e-9);
  // 0 is off; a negative window names the key.
  EXPECT_TRUE(refine_filled(s.frames, filled, reliable, 0.0).report.model["off"].get<bool>());
  EXPECT_TRUE(refine_filled(s.frames, filled, reliable, 0.0, 0.01).report.model["off"].get<bool>());
  try {
    refine_filled(s.frames, filled, reliable, -1.0);
    FAIL() << "a negative window was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.fill_refine");
  }
}

TEST(FillRefine, KeepsTheFillValueWhereTheMeasureIsOnlyNoise) {
  // A textureless stack: every frame is flat grey plus sensor noise, so no frame is sharper than
  // another and the fill value must stay.
  constexpr double kNoise = 0.01;
  std::vector<cv::Mat> frames;
  cv::RNG rng(11);
  for (int i = 0; i < kFrames; ++i) {
    cv::Mat f(kSize, CV_32F, cv::Scalar(0.5));
    cv::Mat n(kSize, CV_32F);
    rng.fill(n, cv::RNG::NORMAL, 0.0, kNoise);
    frames.push_back(f + n);
  }
  const float nan = std::numeric_limits<float>::quiet_NaN();
  cv::Mat reliable(kSize, CV_32F, cv::Scalar(nan));
  reliable.colRange(0, 10).setTo(kNear);
  reliable.colRange(kSize.width - 10, kSize.width).setTo(kFar);
  cv::Mat filled = reliable.clone();
  filled.colRange(10, kSize.width - 10).setTo(kNear);
  const double holes = (kSize.width - 20.0) / kSize.width;
  // Without the noise level the measure's noise moves a good share of the holes.
  const auto blind = refine_filled(frames, filled, reliable, 6.0);
  EXPECT_GT(blind.report.metrics["changed_fraction"].get<double>(), 0.1 * holes);
  // With it (3 standard deviations), almost none: 0.13 % per candidate pair by the normal tail.
  const auto guarded = refine_filled(frames, filled, reliable, 6.0, kNoise, 3.0);
  EXPECT_LT(guarded.report.metrics["changed_fraction"].get<double>(), 0.01 * holes);
  EXPECT_GT(guarded.report.model["measure_margin"].get<double>(), 0.0);
}

TEST(FillRefine, NoiseSpreadOfTheMeasureScalesWithTheNoiseAndShrinksWithTheWindow) {
  const double a = dog_noise_measure_std(0.01, 4.0);
  EXPECT_GT(a, 0.0);
  EXPECT_NEAR(dog_noise_measure_std(0.02, 4.0), 2.0 * a, 1e-12);
  EXPECT_LT(dog_noise_measure_std(0.01, 8.0), a);
}

TEST(IndexMedian, RemovesOddPixelsAndKeepsStraightEdges) {
  cv::Mat index = staircase_index(kSize, 2, 2.25f, 9.75f);
  index.at<float>(20, 10) = 15.0f;  // an outlier inside the left half
  index.at<float>(30, 70) = 9.5f;   // noise on the right half
  index.at<float>(40, 20) = std::numeric_limits<float>::quiet_NaN();
  const EdgeRefineResult r = median_index(index, 11);
  const double quantum = r.report.model["quantum_frames"].get<double>();
  EXPECT_NEAR(quantum, (15.0 - 2.25) / 255.0, 1e-9);
  EXPECT_NEAR(r.index.at<float>(20, 10), 2.25f, quantum);  // → its window's median
  EXPECT_NEAR(r.index.at<float>(30, 70), 9.75f, quantum);
  EXPECT_TRUE(std::isnan(r.index.at<float>(40, 20)));
  // The straight edge between the halves stays where it was, to the column.
  for (int y = 6; y < kSize.height - 6; y += 7) {
    EXPECT_NEAR(r.index.at<float>(y, kEdge - 1), 2.25f, quantum) << y;
    EXPECT_NEAR(r.index.at<float>(y, kEdge), 9.75f, quantum) << y;
  }
  EXPECT_GT(r.report.metrics["changed_fraction"].get<double>(), 0.0);
  const EdgeRefineResult off = median_index(index, 1);
  EXPECT_TRUE(off.report.model["off"].get<bool>());
  EXPECT_FLOAT_EQ(off.index.at<float>(20, 10), 15.0f);
  try {
    median_index(index, 4);
    FAIL() << "an even window was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.index_median");
  }
}

TEST(IndexMedian, KeepsATiltedPlaneToAQuantum) {
  // A plane tilted in x (0.1 frame per px): the window's median is its centre value.
  cv::Mat index(kSize, CV_32F);
  for (int x = 0; x < kSize.width; ++x) index.col(x).setTo(2.0f + 0.1f * static_cast<float>(x));
  const EdgeRefineResult r = median_index(index, 11);
  const double quantum = r.report.model["quantum_frames"].get<double>();
  double worst = 0.0;
  for (int y = 0; y < kSize.height; ++y)
    for (int x = 5; x < kSize.width - 5; ++x)
      worst = std::max(worst, static_cast<double>(std::abs(r.index.at<float>(y, x) - index.at<float>(y, x))));
  EXPECT_LE(worst, quantum);
}

TEST(ConfidenceSpread, LowersConfidenceWhereTheWindowHoldsTwoDepthsByTheStatedAmount) {
  const cv::Mat index = staircase_index(kSize, 2, kNear, kFar);
  cv::Mat confidence(kSize, CV_32F, cv::Scalar(0.8f));
  scale_confidence_by_index_spread(confidence, index, 11, 2.0);
  // On one depth the standard deviation is 0: unchanged.
  EXPECT_FLOAT_EQ(confidence.at<float>(32, 10), 0.8f);
  EXPECT_FLOAT_EQ(confidence.at<float>(32, 80), 0.8f);
  // At the edge's first far column the 11 px window holds 5 near and 6 far columns:
  // variance p(1 − p)(far − near)² with p = 5/11.
  const double p = 5.0 / 11.0, var = p * (1 - p) * (kFar - kNear) * (kFar - kNear);
  EXPECT_NEAR(confidence.at<float>(32, kEdge), 0.8 * std::exp(-var / 4.0), 1e-4);
  EXPECT_THROW(scale_confidence_by_index_spread(confidence, index, 11, 0.0), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
