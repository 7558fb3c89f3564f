#include "psfcam/pipeline/sweep/streaming.hpp"

#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/stabilise.hpp"
#include "synthetic_stack.hpp"

namespace psfcam::pipeline::sweep {
namespace {
using namespace testing;

TEST(StreamingAllInFocus, MatchesBatchResultInAnyArrivalOrder) {
  const cv::Size size(64, 48);
  const auto stack =
      render_stack(one_over_f_texture(size, 61), staircase_index(size, 2, 2.0f, 6.0f), 8, 0.8, 0.002, 3);
  std::vector<cv::Mat> frames16, unit;
  for (const auto& f : stack.frames) {
    cv::Mat q;
    f.convertTo(q, CV_16U, 4095.0);  // 12-bit data
    frames16.push_back(q);
    cv::Mat u;
    q.convertTo(u, CV_32F, 1.0 / 4095.0);
    unit.push_back(u);
  }
  StreamingAllInFocus s(size, 8, 12);
  for (int i : {3, 0, 7, 1, 2, 6, 5, 4}) s.push(frames16[static_cast<std::size_t>(i)], i);
  EXPECT_TRUE(s.complete());
  s.finish();
  const cv::Mat batch = all_in_focus(unit, AllInFocusParams{}).image;
  // Same arithmetic, different summation order: float rounding only.
  EXPECT_LT(cv::norm(s.all_in_focus(), batch, cv::NORM_INF), 1e-5);
  EXPECT_LT(cv::norm(s.frames()[5], unit[5], cv::NORM_INF), 1e-7);
  EXPECT_GT(s.frame_sharpness()[2], 0.0);
}

// A flat, noisy half: no frame's fine weight there stands above the noise, so those pixels take the
// coarse tier, which the live path computes in finish() once the last frame is in. Before that the
// image is the fine tier's everywhere; after it, the batch stage's result.
TEST(StreamingAllInFocus, CoarseTierComesWithFinish) {
  const cv::Size size(64, 48);
  cv::Mat texture = one_over_f_texture(size, 62);
  texture.colRange(32, 64).setTo(0.5);
  const auto stack = render_stack(texture, staircase_index(size, 2, 2.0f, 6.0f), 8, 0.8, 0.01, 5);
  std::vector<cv::Mat> frames16, unit;
  for (const auto& f : stack.frames) {
    cv::Mat q, u;
    f.convertTo(q, CV_16U, 4095.0);
    q.convertTo(u, CV_32F, 1.0 / 4095.0);
    frames16.push_back(q);
    unit.push_back(u);
  }
  StreamingAllInFocus s(size, 8, 12);
  const std::size_t bytes = s.bytes_allocated();
  for (int i = 0; i < 8; ++i) s.push(frames16[static_cast<std::size_t>(i)], i);
  const AllInFocusResult batch = all_in_focus(unit, AllInFocusParams{});
  ASSERT_TRUE(batch.report.model.value("coarse_tier_computed", false));
  const double on_coarse = batch.report.metrics.value("coarse_fraction", 0.0);
  EXPECT_GT(on_coarse, 0.3);  // most of the flat half
  double before = -1.0, after = -1.0;
  const cv::Mat fine_only = s.all_in_focus(&before);
  EXPECT_EQ(before, 0.0);
  EXPECT_GT(cv::norm(fine_only, batch.image, cv::NORM_INF), 1e-4);
  EXPECT_FALSE(s.finished());
  EXPECT_TRUE(s.finish());
  EXPECT_FALSE(s.finish());  // once
  cv::Mat evidence;
  EXPECT_LT(cv::norm(s.all_in_focus(&after, &evidence), batch.image, cv::NORM_INF), 1e-5);
  EXPECT_DOUBLE_EQ(after, on_coarse);
  EXPECT_LT(cv::norm(evidence, batch.evidence, cv::NORM_INF), 1e-5);
  EXPECT_EQ(s.bytes_allocated(), bytes);  // the coarse tier's planes were there from the start
}

// The daemon's path: the frames are taken with the sums kept, and the coarse tier and the image
// come later, over the taken frames, only if the pipeline uses them. They equal those of the
// eager path (finish, image, then take) to the last bit; once released the sums are gone.
TEST(StreamingAllInFocus, FramesTakenWithTheSumsKeptGiveTheSameImageLater) {
  const cv::Size size(64, 48);
  cv::Mat texture = one_over_f_texture(size, 62);
  texture.colRange(32, 64).setTo(0.5);  // a flat half: the coarse tier has pixels to do
  const auto stack = render_stack(texture, staircase_index(size, 2, 2.0f, 6.0f), 8, 0.8, 0.01, 5);
  StreamingAllInFocus eager(size, 8, 12), lazy(size, 8, 12);
  for (int i = 0; i < 8; ++i) {
    cv::Mat q;
    stack.frames[static_cast<std::size_t>(i)].convertTo(q, CV_16U, 4095.0);
    eager.push(q, i);
    lazy.push(q, i);
  }
  ASSERT_TRUE(eager.finish());
  double eager_fraction = -1.0, lazy_fraction = -1.0;
  cv::Mat eager_evidence, lazy_evidence;
  const cv::Mat eager_image = eager.all_in_focus(&eager_fraction, &eager_evidence);
  ASSERT_GT(eager_fraction, 0.0);

  std::vector<cv::Mat> frames = lazy.take_frames(/*keep_sums=*/true);
  ASSERT_EQ(frames.size(), 8u);
  EXPECT_TRUE(lazy.frames().empty());
  EXPECT_EQ(frames[3].u->refcount, 1);  // still the only reference: a warp frees it
  EXPECT_THROW(lazy.push(cv::Mat(size, CV_16U, cv::Scalar(1)), 0), PipelineError);
  // Another frame set is refused, and the coarse tier is still to do.
  EXPECT_THROW(lazy.finish(std::vector<cv::Mat>(frames.begin(), frames.begin() + 7)), PipelineError);
  EXPECT_FALSE(lazy.finished());
  EXPECT_TRUE(lazy.finish(frames));
  const cv::Mat lazy_image = lazy.all_in_focus(&lazy_fraction, &lazy_evidence);
  EXPECT_EQ(cv::norm(lazy_image, eager_image, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(lazy_evidence, eager_evidence, cv::NORM_INF), 0.0);
  EXPECT_EQ(lazy_fraction, eager_fraction);

  lazy.release_sums();
  lazy.release_sums();  // twice is harmless
  EXPECT_LT(lazy.bytes_allocated(), size.area() * sizeof(float));
  EXPECT_THROW(lazy.all_in_focus(), PipelineError);
}

TEST(StreamingAllInFocus, MemoryIsFixedAtConstruction) {
  StreamingAllInFocus s({32, 32}, 4, 16);
  const std::size_t before = s.bytes_allocated();
  const cv::Mat* data0 = &s.frames()[0];
  const uchar* pixels0 = s.frames()[0].data;
  s.push(cv::Mat(32, 32, CV_16U, cv::Scalar(100)), 0);
  EXPECT_EQ(s.bytes_allocated(), before);
  EXPECT_EQ(&s.frames()[0], data0);
  EXPECT_EQ(s.frames()[0].data, pixels0);  // converted into the pre-allocated buffer
  // 4 frames, one stripe of rows (32 rows are one stripe) with its 2 work planes (its weights go
  // into the sums from there: no whole-frame copy), the fine tier's 3 sums, the coarse tier's 2
  // sums and the two tiers' weight maxima; the coarse weight and its 2 work buffers at half size
  // (three quarters of a plane together).
  EXPECT_EQ(before, 32u * 32u * (4u * (4u + 2u + 3u + 4u) + 3u));
}

TEST(StreamingAllInFocus, RejectsBadPushes) {
  StreamingAllInFocus s({32, 32}, 2, 16);
  const cv::Mat ok(32, 32, CV_16U, cv::Scalar(1));
  EXPECT_THROW(s.push(ok, 2), PipelineError);
  EXPECT_THROW(s.push(ok, -1), PipelineError);
  EXPECT_THROW(s.push(cv::Mat(16, 32, CV_16U), 0), PipelineError);
  EXPECT_THROW(s.push(cv::Mat(32, 32, CV_32F), 0), PipelineError);
  s.push(ok, 0);
  EXPECT_THROW(s.push(ok, 0), PipelineError);
  EXPECT_EQ(s.pushed(), 1);
  EXPECT_THROW(StreamingAllInFocus({32, 32}, 0), PipelineError);
  // The same parameter checks as the batch stage, naming the field.
  for (const auto& [p, field] : std::vector<std::pair<AllInFocusParams, std::string>>{
           {AllInFocusParams{6}, "params.d"},
           {AllInFocusParams{7, 1e-10, 2, false, 4}, "params.coarse_d"},
           {AllInFocusParams{7, 1e-10, 2, false, 15, 0.0}, "params.scale_snr"},
           {AllInFocusParams{7, 1e-10, 5}, "params.aif_power"}}) {
    try {
      StreamingAllInFocus bad({32, 32}, 2, 16, p);
      ADD_FAILURE() << field << " was accepted";
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), field);
    }
    EXPECT_THROW(all_in_focus({cv::Mat(32, 32, CV_32F, cv::Scalar(0.5))}, p), PipelineError) << field;
  }
}

// A push filters stripes of rows on the cores (200 rows: up to three stripes): the weights and the
// image are the whole frame's exactly, with the prefilter off and on (each stripe's halo covers what
// the filters reach), and the batch stage gives the same image. The reference sums the whole
// frames' weights in the same order.
TEST(StreamingAllInFocus, StripesOfRowsGiveTheWholeFramesResultExactly) {
  const cv::Size size(96, 200);
  const auto stack =
      render_stack(one_over_f_texture(size, 71), staircase_index(size, 3, 1.0f, 5.0f), 6, 0.8, 0.004, 9);
  for (const bool prefilter : {false, true}) {
    AllInFocusParams p;
    p.prefilter = prefilter;
    p.coarse_d = 0;  // the fine tier only, so the reference needs no noise estimate
    StreamingAllInFocus striped(size, 6, 12, p);
    AllInFocusAccumulator whole(size, p.eps, p.power);
    std::vector<cv::Mat> units;
    for (int i = 0; i < 6; ++i) {
      cv::Mat q, unit;
      stack.frames[static_cast<std::size_t>(i)].convertTo(q, CV_16U, 4095.0);
      striped.push(q, i);
      q.convertTo(unit, CV_32F, 1.0 / 4095.0);
      const cv::Mat w = focus_weight(unit, p.d, prefilter);
      whole.add(unit, w);
      // the mean from the stripes' sums: the whole frame's to the last few bits of a double
      const double mean = cv::mean(w)[0];
      EXPECT_NEAR(striped.frame_sharpness()[static_cast<std::size_t>(i)], mean, 1e-12 * mean) << prefilter;
      units.push_back(unit);
    }
    striped.finish();
    EXPECT_EQ(cv::norm(striped.all_in_focus(), whole.result(), cv::NORM_INF), 0.0) << prefilter;
    // The batch stage on the same frames: the live path's image to the last bit.
    EXPECT_EQ(cv::norm(striped.all_in_focus(), all_in_focus(units, p).image, cv::NORM_INF), 0.0) << prefilter;
  }
}

// take_frames hands the frames over (the caller then holds the only reference to each buffer) and
// frees the rest; no push and no image follow.
TEST(StreamingAllInFocus, TakeFramesHandsTheOnlyReferenceOverAndKeepsTheImage) {
  const cv::Size size(48, 40);
  StreamingAllInFocus s(size, 3, 12);
  cv::RNG rng(5);
  for (int i = 0; i < 3; ++i) {
    cv::Mat f(size, CV_16U);
    rng.fill(f, cv::RNG::UNIFORM, 0, 4096);
    s.push(f, i);
  }
  s.finish();
  std::vector<cv::Mat> frames = s.take_frames();
  ASSERT_EQ(frames.size(), 3u);
  EXPECT_TRUE(s.frames().empty());
  for (const auto& f : frames) {
    ASSERT_NE(f.u, nullptr);
    EXPECT_EQ(f.u->refcount, 1);  // a warp that replaces it frees it
  }
  EXPECT_LT(s.bytes_allocated(), size.area() * sizeof(float));  // the sums and buffers are freed
  EXPECT_THROW(s.all_in_focus(), PipelineError);
  EXPECT_THROW(s.push(cv::Mat(size, CV_16U, cv::Scalar(1)), 0), PipelineError);
}

// The stabiliser's per-frame half made by the pushes gives the stabilisation the stage makes
// without it, to the bit, for still and shaken stacks: the same transforms, the same reductions
// for the index maps, the same frames; every prep is used. Preps made for other tracking
// parameters (full-size tracking, no focus gate) are made again by the stage, with the same result.
TEST(StreamingAllInFocus, TrackingPrepsFromThePushesGiveTheStagesStabilisation) {
  const cv::Size size(192, 160);
  const cv::Mat scene = one_over_f_texture({256, 224}, 52);
  for (double step : {0.0, 1.5}) {
    std::vector<cv::Mat> frames16, unit;
    for (int i = 0; i < 6; ++i) {
      cv::Mat moved;
      const cv::Matx23d m(1, 0, -20 - step * i, 0, 1, -20 + step * i);
      cv::warpAffine(scene, moved, cv::Mat(m), size, cv::INTER_CUBIC, cv::BORDER_REFLECT);
      cv::Mat q;
      blur_by(moved, 0.4 * std::abs(i - 3)).convertTo(q, CV_16U, 4095.0);
      frames16.push_back(q);
      cv::Mat u;
      q.convertTo(u, CV_32F, 1.0 / 4095.0);
      unit.push_back(u);
    }
    const StabiliseResult plain = stabilise_stack(unit, StabiliseParams{});
    StabiliseParams other;
    other.tracking_downscale = 1;
    other.focus_fraction = 0.0;
    for (const StabiliseParams& made_for : {StabiliseParams{}, other}) {
      StreamingAllInFocus s(size, 6, 12);
      s.prepare_tracking(made_for);
      for (int i : {2, 0, 5, 1, 4, 3}) s.push(frames16[static_cast<std::size_t>(i)], i);
      std::vector<TrackingPrep> preps = s.take_tracking();
      ASSERT_EQ(preps.size(), 6u);
      // Allocated before the pushes: the stage's 8-bit image and pyramid are written there.
      EXPECT_FALSE(preps[0].grey8.empty());
      EXPECT_FALSE(preps[0].pyramid.empty());
      EXPECT_TRUE(s.take_tracking().empty());
      const StabiliseResult r = stabilise_stack(s.take_frames(), StabiliseParams{}, std::move(preps));
      const bool fits = made_for.tracking_downscale == 2;
      EXPECT_EQ(r.report.metrics.value("frames_prepared_as_they_arrived", -1), fits ? 6 : 0);
      ASSERT_EQ(r.model, plain.model) << "step " << step;
      EXPECT_EQ(r.model == MotionModel::identity, step == 0.0);
      for (std::size_t i = 0; i < 6; ++i) {
        EXPECT_EQ(cv::norm(cv::Mat(r.to_reference[i]), cv::Mat(plain.to_reference[i]), cv::NORM_INF), 0.0)
            << i;
        EXPECT_EQ(cv::norm(r.frames[i], plain.frames[i], cv::NORM_INF), 0.0) << i;
      }
      ASSERT_EQ(r.reduced.size(), plain.reduced.size());
      for (std::size_t i = 0; i < r.reduced.size(); ++i)
        EXPECT_EQ(cv::norm(r.reduced[i], plain.reduced[i], cv::NORM_INF), 0.0) << i;
    }
  }
}

TEST(StreamingAllInFocus, TrackingPrepsAreAskedForBeforeThePushes) {
  const cv::Size size(64, 48);
  StreamingAllInFocus s(size, 2, 12);
  EXPECT_TRUE(s.take_tracking().empty());
  s.push(cv::Mat(size, CV_16U, cv::Scalar(100)), 0);
  EXPECT_THROW(s.prepare_tracking(StabiliseParams{}), PipelineError);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
