#include "psfcam/pipeline/sweep/stabilise.hpp"

#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <numbers>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/stack_io.hpp"
#include "psfcam/sim/simulate.hpp"
#include "synthetic_stack.hpp"

namespace psfcam::pipeline::sweep {
namespace {
using namespace testing;

// A stack whose frame i is the scene seen through `motion(i)` (scene → frame), blurred by its
// distance from focus: camera shake and focus breathing on top of the defocus change.
std::vector<cv::Mat> moving_stack(const cv::Mat& scene, int n, const std::function<cv::Matx33d(int)>& motion,
                                  cv::Size out_size) {
  std::vector<cv::Mat> frames;
  cv::RNG rng(99);
  for (int i = 0; i < n; ++i) {
    cv::Mat warped;
    cv::warpPerspective(scene, warped, cv::Mat(motion(i)), out_size, cv::INTER_CUBIC, cv::BORDER_REFLECT);
    cv::Mat f = blur_by(warped, 0.3 * std::abs(i - n / 2.0));
    cv::Mat noise(out_size, CV_32F);
    rng.fill(noise, cv::RNG::NORMAL, 0.0, 0.002);
    frames.push_back(f + noise);
  }
  return frames;
}

cv::Matx33d shift(double dx, double dy) { return {1, 0, dx, 0, 1, dy, 0, 0, 1}; }

cv::Matx33d scale_about(double s, cv::Point2d c) {
  return shift(c.x, c.y) * cv::Matx33d(s, 0, 0, 0, s, 0, 0, 0, 1) * shift(-c.x, -c.y);
}

// Residual misalignment (px) of frame i after stabilisation: where a reference-frame pixel's scene
// point lands in frame i versus where to_reference maps it.
double alignment_error_px(const StabiliseResult& r, const std::function<cv::Matx33d(int)>& motion, int i,
                          cv::Size size) {
  const cv::Matx33d truth_i_to_ref = motion(r.reference_frame) * motion(i).inv();
  double worst = 0.0;
  for (const cv::Point2d p :
       {cv::Point2d(10, 10), cv::Point2d(size.width - 10.0, 10),
        cv::Point2d(size.width / 2.0, size.height / 2.0), cv::Point2d(10, size.height - 10.0),
        cv::Point2d(size.width - 10.0, size.height - 10.0)}) {
    const cv::Vec3d a = truth_i_to_ref * cv::Vec3d(p.x, p.y, 1),
                    b = r.to_reference[static_cast<std::size_t>(i)] * cv::Vec3d(p.x, p.y, 1);
    worst = std::max(worst, std::hypot(a[0] / a[2] - b[0] / b[2], a[1] / a[2] - b[1] / b[2]));
  }
  return worst;
}

const cv::Size kSize(192, 160);

TEST(Stabilise, StaticStackNeedsNoMotionModel) {
  const cv::Mat scene = one_over_f_texture(kSize, 41);
  auto motion = [](int) { return cv::Matx33d::eye(); };
  const auto r = stabilise_stack(moving_stack(scene, 8, motion, kSize), StabiliseParams{});
  EXPECT_EQ(r.model, MotionModel::identity) << r.report.to_json().dump();
}

// Frames left unmoved come back with their 2× reductions (the index maps' first coarser level):
// exactly cv::pyrDown of each returned frame. Moved frames come back without them, since the
// reductions were of the frames before their warp.
TEST(Stabilise, UnmovedFramesComeWithTheirReductionsAndMovedOnesWithout) {
  const cv::Mat scene = one_over_f_texture({256, 224}, 41);
  auto still = [](int) { return cv::Matx33d::eye(); };
  const auto r = stabilise_stack(moving_stack(scene, 6, still, kSize), StabiliseParams{});
  ASSERT_EQ(r.model, MotionModel::identity);
  ASSERT_EQ(r.reduced.size(), r.frames.size());
  for (std::size_t i = 0; i < r.frames.size(); ++i) {
    cv::Mat want;
    cv::pyrDown(r.frames[i], want);
    ASSERT_EQ(r.reduced[i].size(), want.size()) << i;
    EXPECT_EQ(cv::norm(r.reduced[i], want, cv::NORM_INF), 0.0) << i;
  }
  auto shake = [](int i) { return shift(1.5 * i, -1.0 * i); };
  const auto moved = stabilise_stack(moving_stack(scene, 6, shake, kSize), StabiliseParams{});
  ASSERT_NE(moved.model, MotionModel::identity);
  EXPECT_TRUE(moved.reduced.empty());
  StabiliseParams full_size;
  full_size.tracking_downscale = 1;
  EXPECT_TRUE(stabilise_stack(moving_stack(scene, 6, still, kSize), full_size).reduced.empty());
}

TEST(Stabilise, AOneFrameStackIsReturnedAsItIs) {
  const cv::Mat scene = one_over_f_texture(kSize, 43);
  auto motion = [](int) { return cv::Matx33d::eye(); };
  const auto r = stabilise_stack(moving_stack(scene, 1, motion, kSize), StabiliseParams{});
  EXPECT_EQ(r.model, MotionModel::identity);
  ASSERT_EQ(r.frames.size(), 1u);
  EXPECT_EQ(r.reference_frame, 0);
}

// Hand shake of 0.5 px per frame, the largest excursion 0.71 px: below a pixel, but real motion
// the BIC reads as translation, and left in it costs every frame a sub-pixel misregistration
// against its neighbours (on the independent suite's shaken stacks, 7 dB of all-in-focus PSNR).
// The defaults apply the model the BIC chose, whatever the size of the motion.
TEST(Stabilise, SubPixelShakeGetsTheBicsTranslationWithDefaults) {
  const cv::Mat scene = one_over_f_texture(kSize, 43);
  auto motion = [](int i) { return shift(i % 2 ? 0.5 : 0.0, (i / 2) % 2 ? 0.5 : 0.0); };
  const auto r = stabilise_stack(moving_stack(scene, 8, motion, kSize), StabiliseParams{});
  ASSERT_EQ(r.model, MotionModel::translation) << r.report.to_json().dump();
  EXPECT_LT(r.report.metrics["max_corner_displacement_px"].get<double>(), 1.0);
  // The warp was applied (unwarped, every frame but 0 stays 0.5–0.71 px off the reference). LK on
  // 0.5-scale features is precise to ~0.05 px per pair; chains of ≤ 4 pairs accumulate it.
  for (int i = 0; i < 8; ++i) EXPECT_LT(alignment_error_px(r, motion, i, kSize), 0.2) << "frame " << i;
}

// The stack is taken by value, and cv::Mat copies share pixels: warping must leave the caller's
// frames as they were. (It once wrote each warp into the previous frame's buffer, so a second
// run on the same frames — the DoG baseline after eq 6.16 in the simulator tests — saw every
// frame replaced by a warped neighbour; DoG fell from 0.98 to 0.57 on the shaken staircase.)
TEST(Stabilise, CallersFramesAreNotOverwritten) {
  const cv::Mat scene = one_over_f_texture({256, 224}, 44);
  auto motion = [](int i) { return shift(1.5 * i, -1.0 * i); };
  const auto frames = moving_stack(scene, 6, motion, kSize);
  std::vector<cv::Mat> before;
  for (const auto& f : frames) before.push_back(f.clone());
  const auto r = stabilise_stack(frames, StabiliseParams{});  // shallow copies of `frames`
  ASSERT_NE(r.model, MotionModel::identity);
  for (std::size_t i = 0; i < frames.size(); ++i)
    EXPECT_EQ(cv::norm(frames[i], before[i], cv::NORM_INF), 0.0) << i;
}

TEST(Stabilise, HandShakeIsTranslationAndIsRemoved) {
  const cv::Mat scene = one_over_f_texture({256, 224}, 42);
  // Shake of a few px between frames (scene is larger, so no border enters the frame).
  auto motion = [](int i) { return shift(-20 - 3.0 * std::sin(i * 1.3), -20 - 2.0 * std::cos(i * 0.7)); };
  const auto r = stabilise_stack(moving_stack(scene, 8, motion, kSize), StabiliseParams{});
  EXPECT_EQ(r.model, MotionModel::translation) << r.report.to_json().dump();
  // LK on 0.5-scale features is precise to ~0.05 px per pair; chains of ≤ 4 pairs accumulate it.
  for (int i = 0; i < 8; ++i) EXPECT_LT(alignment_error_px(r, motion, i, kSize), 0.25) << "frame " << i;
}

TEST(Stabilise, FocusBreathingIsSimilarityAndIsRemoved) {
  const cv::Mat scene = one_over_f_texture({256, 224}, 43);
  // Magnification grows 0.4 % per frame about the optical centre (a lens sweep's breathing).
  const cv::Point2d c(kSize.width / 2.0, kSize.height / 2.0);
  auto motion = [&](int i) { return scale_about(1.0 + 0.004 * i, c) * shift(-20, -20); };
  const auto r = stabilise_stack(moving_stack(scene, 8, motion, kSize), StabiliseParams{});
  EXPECT_EQ(r.model, MotionModel::similarity) << r.report.to_json().dump();
  for (int i = 0; i < 8; ++i) EXPECT_LT(alignment_error_px(r, motion, i, kSize), 0.3) << "frame " << i;
  EXPECT_NEAR(r.report.metrics["max_scale_change"].get<double>(), 1.004 * 1.004 * 1.004 * 1.004 - 1.0, 0.002);
}

TEST(Stabilise, SeparableShiftMatchesCubicWarp) {
  const cv::Mat f = one_over_f_texture({96, 80}, 44);
  // Shifts on warpAffine's 1/32 px interpolation grid, so both sample at the same positions.
  for (const cv::Point2d t : {cv::Point2d(0.25, -1.75), cv::Point2d(-2.5, 3.125), cv::Point2d(4.0, 0.0)}) {
    cv::Mat ours, warped;
    shift_bicubic(f, t.x, t.y, ours);
    cv::warpAffine(f, warped, cv::Matx23d(1, 0, t.x, 0, 1, t.y), f.size(), cv::INTER_CUBIC,
                   cv::BORDER_REPLICATE);
    // Same kernel at the same positions: only float rounding differs (values are 0.15..0.85).
    const cv::Rect inner(6, 6, f.cols - 12, f.rows - 12);
    EXPECT_LT(cv::norm(ours(inner), warped(inner), cv::NORM_INF), 1e-4) << t;
  }
}

// The shift reads the frame with clamped rows and columns instead of a replicate-padded copy: over
// the whole image, borders included, it matches the padded copy filtered by OpenCV with the same
// taps, for shifts within the taps' reach and far beyond it (37 px), both ways, on both axes, and
// on an image narrower than the taps. Only the order of the float sums differs (values 0.15..0.85;
// both sum 8×8 products of weights ≤ 1).
TEST(Stabilise, ShiftWithClampedReadsMatchesThePaddedCopy) {
  const auto padded_shift = [](const cv::Mat& f, double dx, double dy, bool lanczos) {
    const double sx = -dx, sy = -dy;
    const int wx = static_cast<int>(std::floor(sx)), wy = static_cast<int>(std::floor(sy));
    const int first = lanczos ? -3 : -1, taps = lanczos ? 8 : 4;
    const int pad = std::max(std::abs(wx), std::abs(wy)) + taps + 1;
    cv::Mat padded, out;
    cv::copyMakeBorder(f, padded, pad, pad, pad, pad, cv::BORDER_REPLICATE);
    cv::Mat kx(taps, 1, CV_32F), ky(taps, 1, CV_32F);
    for (int i = 0; i < taps; ++i) {
      const double fx = sx - wx, fy = sy - wy;
      // The shift's own weights, read back from a shift of a unit impulse.
      cv::Mat impulse(1, 2 * taps + 1, CV_32F, cv::Scalar(0)), response;
      impulse.at<float>(0, taps) = 1.0f;
      (lanczos ? shift_lanczos4 : shift_bicubic)(impulse, -fx, 0.0, response);
      kx.at<float>(i) = response.at<float>(0, taps - first - i);
      cv::Mat impulse_y(2 * taps + 1, 1, CV_32F, cv::Scalar(0)), response_y;
      impulse_y.at<float>(taps, 0) = 1.0f;
      (lanczos ? shift_lanczos4 : shift_bicubic)(impulse_y, 0.0, -fy, response_y);
      ky.at<float>(i) = response_y.at<float>(taps - first - i, 0);
    }
    const cv::Mat view = padded(cv::Rect(pad + wx, pad + wy, f.cols, f.rows));
    cv::sepFilter2D(view, out, CV_32F, kx, ky, cv::Point(-first, -first), 0.0, cv::BORDER_REPLICATE);
    return out;
  };
  const cv::Mat wide = one_over_f_texture({97, 83}, 46);
  const cv::Mat narrow = one_over_f_texture({5, 40}, 47);
  for (const bool lanczos : {true, false})
    for (const cv::Point2d t : {cv::Point2d(0.3, -1.7), cv::Point2d(-2.5, 3.125), cv::Point2d(37.4, -0.6),
                                cv::Point2d(-0.2, -41.9)})
      for (const cv::Mat* f : {&wide, &narrow}) {
        cv::Mat ours;
        (lanczos ? shift_lanczos4 : shift_bicubic)(*f, t.x, t.y, ours);
        ASSERT_EQ(ours.size(), f->size());
        EXPECT_LT(cv::norm(ours, padded_shift(*f, t.x, t.y, lanczos), cv::NORM_INF), 2e-6)
            << t << (lanczos ? " lanczos" : " cubic") << " " << f->cols << "x" << f->rows;
      }
  // In place: the shift reads the frame it replaces.
  cv::Mat same = wide.clone(), want;
  shift_lanczos4(wide, 1.5, -2.25, want);
  shift_lanczos4(same, 1.5, -2.25, same);
  EXPECT_EQ(cv::norm(same, want, cv::NORM_INF), 0.0);
}

// Amplitude left of a horizontal cosine at `cycles_per_px` after a shift of `dx` px and back by the
// whole part, measured against the exact shifted cosine by least squares (the interior only).
double passed_amplitude(void (*shifter)(const cv::Mat&, double, double, cv::Mat&), double cycles_per_px,
                        double dx) {
  cv::Mat f(16, 128, CV_32F);
  for (int y = 0; y < f.rows; ++y)
    for (int x = 0; x < f.cols; ++x)
      f.at<float>(y, x) = static_cast<float>(std::cos(2 * std::numbers::pi * cycles_per_px * x));
  cv::Mat out;
  shifter(f, dx, 0.0, out);
  double num = 0.0, den = 0.0;
  for (int x = 16; x < f.cols - 16; ++x) {
    const double truth = std::cos(2 * std::numbers::pi * cycles_per_px * (x - dx));
    num += out.at<float>(8, x) * truth;
    den += truth * truth;
  }
  return num / den;
}

TEST(Stabilise, Lanczos4ShiftKeepsFineDetailAtEverySubPixelOffset) {
  // At 0.35 cycles/px (0.7 of Nyquist) a half-pixel cubic shift passes about 0.72 of the amplitude
  // and a whole-pixel one all of it: a shaken stack's frames would lose different amounts of
  // detail, which the focus measure reads as focus. Lanczos-4 passes ≥ 0.95 at every offset.
  for (const double frac : {0.0, 0.25, 0.5, 0.75}) {
    EXPECT_GT(passed_amplitude(shift_lanczos4, 0.35, 2.0 + frac), 0.95) << frac;
    EXPECT_LT(passed_amplitude(shift_lanczos4, 0.35, 2.0 + frac), 1.05) << frac;
  }
  EXPECT_LT(passed_amplitude(shift_bicubic, 0.35, 2.5), 0.8);
  EXPECT_NEAR(passed_amplitude(shift_bicubic, 0.35, 2.0), 1.0, 1e-4);
  // A whole-pixel Lanczos shift is exact, and a flat image stays flat at any offset.
  const cv::Mat f = one_over_f_texture({96, 80}, 45);
  cv::Mat a, b;
  shift_lanczos4(f, -3.0, 2.0, a);
  cv::warpAffine(f, b, cv::Matx23d(1, 0, -3, 0, 1, 2), f.size(), cv::INTER_NEAREST, cv::BORDER_REPLICATE);
  const cv::Rect inner(6, 6, f.cols - 12, f.rows - 12);
  EXPECT_LT(cv::norm(a(inner), b(inner), cv::NORM_INF), 1e-5);
  shift_lanczos4(cv::Mat(40, 40, CV_32F, cv::Scalar(0.4)), 0.37, -1.61, a);
  EXPECT_LT(cv::norm(a - 0.4, cv::NORM_INF), 1e-5);
}

TEST(Stabilise, DefaultWarpIsLanczos4AndReportsIt) {
  const cv::Mat scene = one_over_f_texture({256, 224}, 46);
  auto motion = [](int i) { return shift(-20 + 0.5 * (i % 2), -20 + 0.5 * ((i / 2) % 2)); };
  const auto r = stabilise_stack(moving_stack(scene, 6, motion, kSize), StabiliseParams{});
  ASSERT_EQ(r.model, MotionModel::translation) << r.report.to_json().dump();
  EXPECT_EQ(r.report.model.value("interpolation", ""), "lanczos4");
  StabiliseParams bad;
  bad.interpolation = "nearest";
  EXPECT_THROW(stabilise_stack(moving_stack(scene, 3, motion, kSize), bad), PipelineError);
}

TEST(Stabilise, ModelChoiceFollowsBicOnExactPoints) {
  // Points under a pure affine shear (noise 0.02 px, below the 0.05 px precision floor): affine
  // fits to the floor, lower orders leave residuals; the homography's two extra parameters buy
  // nothing, so BIC stops at affine.
  std::vector<cv::Point2f> a, b;
  cv::RNG rng(5);
  const cv::Matx33d t(1.01, 0.03, 2.0, -0.02, 0.99, -1.0, 0, 0, 1);
  for (int i = 0; i < 200; ++i) {
    const cv::Point2f p(rng.uniform(0.f, 200.f), rng.uniform(0.f, 200.f));
    const cv::Vec3d q = t * cv::Vec3d(p.x, p.y, 1);
    a.push_back(p);
    b.emplace_back(static_cast<float>(q[0] + rng.gaussian(0.02)),
                   static_cast<float>(q[1] + rng.gaussian(0.02)));
  }
  const auto fits = fit_motion_models(a, b, 1.0);
  ASSERT_EQ(fits.size(), 5u);
  EXPECT_LT(fits[3].clipped_rss_px2, fits[2].clipped_rss_px2);
  EXPECT_EQ(choose_motion_model({fits}, 0.05), MotionModel::affine);
}

TEST(Stabilise, OffLeavesFramesUntouchedAndUnknownModeThrows) {
  std::vector<cv::Mat> frames = {cv::Mat(32, 32, CV_32F, cv::Scalar(0.1)),
                                 cv::Mat(32, 32, CV_32F, cv::Scalar(0.2))};
  StabiliseParams p;
  p.mode = "off";
  const auto r = stabilise_stack(frames, p);
  EXPECT_EQ(r.model, MotionModel::identity);
  EXPECT_FLOAT_EQ(r.frames[1].at<float>(3, 3), 0.2f);
  p.mode = "rigid";
  EXPECT_THROW(stabilise_stack(frames, p), PipelineError);
}

TEST(Stabilise, PairsWhoseTracksFollowNoiseStayUnregistered) {
  // A static, very weak texture under noise three times its contrast: LK finds corners in the
  // noise and follows it, so no model explains most tracks. Forcing the translation model must
  // not chain invented shifts onto the frames.
  const cv::Mat scene = one_over_f_texture({160, 128}, 45, 1.0, 0.49, 0.51);
  std::vector<cv::Mat> frames;
  cv::RNG rng(7);
  for (int i = 0; i < 6; ++i) {
    cv::Mat noise(scene.size(), CV_32F);
    rng.fill(noise, cv::RNG::NORMAL, 0.0, 0.03);
    frames.push_back(scene + noise);
  }
  StabiliseParams p;
  p.mode = "translation";
  const auto r = stabilise_stack(frames, p);
  const int unregistered = r.report.metrics["pairs_unregistered"].get<int>();
  double worst = 0.0;
  for (const auto& t : r.to_reference) worst = std::max(worst, std::hypot(t(0, 2), t(1, 2)));
  std::printf("noise stack: %s, %d of 5 pairs unregistered, largest shift %.2f px\n",
              r.report.model["reason"].get<std::string>().c_str(), unregistered, worst);
  EXPECT_LT(worst, 0.5);  // the scene does not move; half a pixel would already blur the index
  // The dense fallback fits the noise too (correlation 0.1–0.25), below the response it needs.
  EXPECT_EQ(r.report.metrics["pairs_densely_registered"].get<int>(), 0) << r.report.to_json().dump();
  p.min_inlier_fraction = 0.0;  // without the check the same tracks are chained into motion
  const auto unchecked = stabilise_stack(frames, p);
  double drift = 0.0;
  for (const auto& t : unchecked.to_reference) drift = std::max(drift, std::hypot(t(0, 2), t(1, 2)));
  std::printf("without the inlier check: largest shift %.2f px\n", drift);
  EXPECT_GT(drift, worst);
}

TEST(Stabilise, PairsTheTracksDoNotExplainAreRegisteredDensely) {
  // Hand shake of 1.5 px per frame on a defocused, low-contrast texture. With no pair allowed to
  // pass the inlier check (as on weak texture far from focus, where the corners fail), every pair
  // is registered by the dense ECC fallback, to within a tenth of a pixel; without the fallback
  // the pairs are left unregistered and the frames keep their shake.
  cv::Mat scene;
  cv::GaussianBlur(one_over_f_texture({256, 224}, 47, 1.0, 0.4, 0.6), scene, cv::Size(), 2.0);
  const std::array<cv::Point2d, 6> walk = {cv::Point2d(0, 0),      cv::Point2d(1.5, 0),
                                           cv::Point2d(1.5, 1.5),  cv::Point2d(0.4, 2.5),
                                           cv::Point2d(-1.0, 2.1), cv::Point2d(-1.3, 0.6)};
  auto motion = [&](int i) {
    return shift(-20 + walk[static_cast<std::size_t>(i)].x, -20 + walk[static_cast<std::size_t>(i)].y);
  };
  const auto frames = moving_stack(scene, 6, motion, kSize);
  StabiliseParams p;
  p.mode = "translation";
  p.min_inlier_fraction = 1.01;
  const auto r = stabilise_stack(frames, p);
  EXPECT_EQ(r.report.metrics["pairs_densely_registered"].get<int>(), 5) << r.report.to_json().dump();
  EXPECT_EQ(r.report.metrics["pairs_unregistered"].get<int>(), 0);
  for (int i = 0; i < 6; ++i) EXPECT_LT(alignment_error_px(r, motion, i, kSize), 0.1) << "frame " << i;
  p.dense_fallback = false;
  const auto without = stabilise_stack(frames, p);
  EXPECT_EQ(without.report.metrics["pairs_unregistered"].get<int>(), 5);
  EXPECT_GT(alignment_error_px(without, motion, 0, kSize), 2.0);  // 2.5 px from the reference (frame 3)
}

TEST(Stabilise, TexturelessStackFallsBackToIdentity) {
  std::vector<cv::Mat> frames(4, cv::Mat(64, 64, CV_32F, cv::Scalar(0.5)));
  StabiliseParams p;
  p.mode = "translation";
  const auto r = stabilise_stack(frames, p);
  EXPECT_EQ(r.model, MotionModel::identity);
  EXPECT_NE(r.report.model["reason"].get<std::string>().find("too few"), std::string::npos);
}

// A still camera in front of a staircase whose steps are 32 px wide and blurred by up to 100 px:
// next to each occlusion edge the defocused far step's texture slides as the blur changes (the
// near step truncates it), by up to 1 px per frame. Tracked everywhere, those corners made the
// BIC choose an affine model and chaining invented 13 px of shift and 5 % of scale (index ±1
// 0.905 → 0.940 and all-in-focus 16.7 → 25.4 dB once it stopped). Tracked only where a frame of
// the pair is near its sharpest (focus_fraction), every frame but the last stays within 1.5 px.
// Known remainder: the last pair, whose in-focus band is the 32 px step at the frame's edge,
// keeps about 5 px of spurious shift in this draw (docs/results/sweep/history-2026-12.md).
TEST(Stabilise, StillCameraBeforeOcclusionEdgesStaysNearlyUnwarped) {
  const auto s = sim::simulate("staircase", "sweep", sim::load_rig("sim-voicecoil"),
                               {{"width", 256}, {"height", 192}, {"texture", "strong"}});
  std::vector<cv::Mat> frames;
  for (const auto& f : s.frames) frames.push_back(to_unit_grey(f, 12));
  StabiliseParams all_corners;
  all_corners.focus_fraction = 0.0;
  const StabiliseResult ungated = stabilise_stack(frames, all_corners);
  const StabiliseResult gated = stabilise_stack(frames, StabiliseParams{});
  // Largest shift of any frame but the last onto the reference.
  auto largest = [](const StabiliseResult& r) {
    double m = 0.0;
    for (std::size_t i = 0; i + 1 < r.to_reference.size(); ++i)
      m = std::max(m, std::hypot(r.to_reference[i](0, 2), r.to_reference[i](1, 2)));
    return m;
  };
  std::printf(
      "still staircase: every corner -> %s, largest shift %.2f px; focus-gated -> %s, %.2f px (last frame "
      "%.2f)\n",
      to_string(ungated.model), largest(ungated), to_string(gated.model), largest(gated),
      std::hypot(gated.to_reference.back()(0, 2), gated.to_reference.back()(1, 2)));
  EXPECT_GT(largest(ungated), 5.0);  // the failure being guarded
  EXPECT_LT(largest(gated), 1.5);    // measured 0.97: a slow drift over the far frames
  EXPECT_LT(gated.report.metrics["corners_in_focus_mean"].get<double>(),
            gated.report.metrics["corners_detected_mean"].get<double>());
}

// Weak texture behind moving balls, camera still: the tracks fail on many pairs, and dense ECC on
// the smooth, deeply defocused frames slid 26–50 px along the balls on four of them (correlation
// 0.97–0.99, above the unmoved pair's). Chained, the far frames drifted 290 px and not one pixel's
// index came out within ±1 frame. A dense shift beyond dense_max_shift_px leaves its pair
// unregistered.
TEST(Stabilise, DenseFallbackNeverChainsAnImplausibleShift) {
  const auto s = sim::simulate("balls", "sweep", sim::load_rig("sim-voicecoil"),
                               {{"width", 512}, {"height", 384}, {"texture", "weak"}, {"seed", 25}});
  std::vector<cv::Mat> frames;
  for (const auto& f : s.frames) frames.push_back(to_unit_grey(f, 12));
  auto largest = [](const StabiliseResult& r) {
    double m = 0.0;
    for (const auto& t : r.to_reference) m = std::max(m, std::hypot(t(0, 2), t(1, 2)));
    return m;
  };
  StabiliseParams unbounded;
  unbounded.max_step_px = 1e9;
  const StabiliseResult slid = stabilise_stack(frames, unbounded);
  const StabiliseResult bounded = stabilise_stack(frames, StabiliseParams{});
  std::printf("still camera, moving balls: unbounded dense shifts -> %.1f px; default -> %.2f px\n",
              largest(slid), largest(bounded));
  EXPECT_GT(largest(slid), 20.0);    // the failure being guarded (measured 292 px)
  EXPECT_LT(largest(bounded), 4.0);  // the camera did not move
  EXPECT_EQ(bounded.report.model["max_step_px"].get<double>(), 5.0);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
