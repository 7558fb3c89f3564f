#include "psfcam/optics/sweep_plan.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>

#include "psfcam/optics/thin_lens.hpp"

namespace psfcam::optics {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

bool has_violation(const SweepPlan& plan, const std::string& limit) {
  return std::any_of(plan.violations.begin(), plan.violations.end(),
                     [&](const PlanViolation& v) { return v.limit == limit; });
}

bool has_suggestion(const SweepPlan& plan, const std::string& text) {
  return std::any_of(plan.suggestions.begin(), plan.suggestions.end(),
                     [&](const std::string& s) { return s.find(text) != std::string::npos; });
}

// A voice-coil envelope with room on both sides of the prototype's 9.0–9.21 mm sweep.
ActuatorEnvelope roomy_voice_coil() {
  ActuatorEnvelope a;
  a.min_mm = 0.0;
  a.max_mm = 0.5;
  a.max_speed_mm_s = 20.0;
  a.max_accel_mm_s2 = 2000.0;
  a.lens_sensor_mm_at_zero = 8.95;
  a.mm_per_unit = 1.0;
  return a;
}

TEST(SweepPlan, ReproducesThesisPrototype) {
  // 9 mm f/1.4, 2.2 µm pixels, c = 2 px = 4.4 µm, 120 fps, 0.4 m → ∞ (thesis §6.3, prototype 1).
  const SweepPlan plan = plan_sweep(SweepRequest{});
  EXPECT_DOUBLE_EQ(plan.coc_mm, 0.0044);
  EXPECT_NEAR(plan.step_mm, 0.01232, 1e-15);    // 2·c·N (eq 6.11)
  EXPECT_NEAR(plan.speed_mm_s, 1.4784, 1e-12);  // 2·c·N·P (eq 6.12); the thesis: 1.47 mm/s
  // Far anchor u = f·(1 + cN/f) = 9.00616 mm, near anchor (1 − cN/f)·v(0.4 m) = 9.20086 mm:
  // 0.19470 mm = 15.80 steps -> 17 frames.
  EXPECT_EQ(plan.frame_count, 17);
  EXPECT_NEAR(plan.total_time_s, 17.0 / 120.0, 1e-15);
  EXPECT_NEAR(plan.u_end_mm, 9.00616, 1e-12);
  EXPECT_NEAR(plan.u_start_mm, 9.00616 + 16 * 0.01232, 1e-12);
  // The thesis: the sensor moves < 0.3 mm, in ~0.2 s.
  EXPECT_LT(plan.u_start_mm - plan.u_end_mm, 0.3);
  EXPECT_LT(plan.total_time_s, 0.21);
  ASSERT_EQ(plan.frames.size(), 17u);
  EXPECT_EQ(plan.frames.back().z_far_m, kInf);
  EXPECT_LE(plan.covered_near_m, 0.4);
  EXPECT_GT(plan.covered_near_m, 0.39);  // overshoot below one step
  EXPECT_TRUE(plan.feasible());
}

TEST(SweepPlan, ConsecutiveDepthsOfFieldLeaveNoGap) {
  for (double z_max : {kInf, 5.0, 1.0}) {
    SweepRequest request;
    request.z_max_m = z_max;
    const SweepPlan plan = plan_sweep(request);
    for (std::size_t i = 1; i < plan.frames.size(); ++i) {
      // Far limit of frame i−1 must lie at or beyond the near limit of frame i (overlap ≥ 0).
      EXPECT_GE(plan.frames[i - 1].z_far_m, plan.frames[i].z_near_m) << i;
      // ... and the overlap stays a small part of a DOF (constant step 2cN vs exact u-proportional step).
      const double overlap_diopter = 1 / plan.frames[i].z_near_m - 1 / plan.frames[i - 1].z_far_m;
      const double width_diopter =
          1 / plan.frames[i].z_near_m - (std::isinf(plan.frames[i].z_far_m) ? 0 : 1 / plan.frames[i].z_far_m);
      EXPECT_LT(overlap_diopter, 0.05 * width_diopter) << i;
    }
    EXPECT_LE(plan.covered_near_m, request.z_min_m);
    EXPECT_GE(plan.covered_far_m, z_max * (1 - 1e-12));
  }
}

TEST(SweepPlan, FramesRoundTripThroughThinLens) {
  const SweepPlan plan = plan_sweep(SweepRequest{}, roomy_voice_coil());
  for (const SweepFrame& frame : plan.frames) {
    if (std::isinf(frame.focus_distance_m)) continue;
    EXPECT_NEAR(lens_sensor_for_focus_mm(9.0, frame.focus_distance_m), frame.lens_sensor_mm, 1e-9);
    EXPECT_NEAR(frame.actuator_mm, frame.lens_sensor_mm - 8.95, 1e-12);
    EXPECT_NEAR(frame.t_mid_s, frame.index / 120.0, 1e-15);
  }
  EXPECT_DOUBLE_EQ(plan.actuator_start_mm, plan.frames.front().actuator_mm);
  EXPECT_DOUBLE_EQ(plan.actuator_end_mm, plan.frames.back().actuator_mm);
  // Focus moves monotonically from near to far.
  for (std::size_t i = 1; i < plan.frames.size(); ++i) {
    EXPECT_LT(plan.frames[i].lens_sensor_mm, plan.frames[i - 1].lens_sensor_mm);
  }
}

TEST(SweepPlan, RunUpIsSpeedSquaredOverTwiceAcceleration) {
  const SweepPlan plan = plan_sweep(SweepRequest{}, roomy_voice_coil());
  EXPECT_NEAR(plan.run_up_mm, 1.4784 * 1.4784 / (2 * 2000.0), 1e-15);
  EXPECT_NEAR(plan.run_up_s, 1.4784 / 2000.0, 1e-15);
  // Motion towards smaller u: run-up starts above frame 0's exposure start, run-out ends below the last
  // exposure.
  EXPECT_NEAR(plan.actuator_run_up_start_mm, plan.actuator_start_mm + plan.step_mm / 2 + plan.run_up_mm,
              1e-12);
  EXPECT_NEAR(plan.actuator_run_out_end_mm, plan.actuator_end_mm - plan.step_mm / 2 - plan.run_up_mm, 1e-12);
  EXPECT_TRUE(plan.feasible());
}

TEST(SweepPlan, ActuatorUnitsFollowMmPerUnit) {
  ActuatorEnvelope a = roomy_voice_coil();
  a.mm_per_unit = -0.01;  // e.g. steps of 10 µm, positive position moving the lens towards the sensor
  a.lens_sensor_mm_at_zero = 9.25;
  a.min_mm = 0;
  a.max_mm = 40;
  a.max_speed_mm_s = 1000;
  a.max_accel_mm_s2 = 1e6;
  const SweepPlan plan = plan_sweep(SweepRequest{}, a);
  EXPECT_NEAR(plan.actuator_speed_mm_s, 147.84, 1e-9);
  EXPECT_NEAR(plan.actuator_start_mm, (plan.u_start_mm - 9.25) / -0.01, 1e-9);
  EXPECT_GT(plan.actuator_end_mm, plan.actuator_start_mm);
  EXPECT_TRUE(plan.feasible()) << (plan.violations.empty() ? "" : plan.violations[0].message);
}

TEST(SweepPlan, RunOutPastTheTravelIsAnAccelerationViolation) {
  ActuatorEnvelope a = roomy_voice_coil();
  a.lens_sensor_mm_at_zero = 9.0;  // the last exposure ends exactly at u = f = actuator 0
  const SweepPlan plan = plan_sweep(SweepRequest{}, a);
  EXPECT_TRUE(has_violation(plan, "acceleration"));
  EXPECT_FALSE(has_violation(plan, "travel"));
  EXPECT_TRUE(has_suggestion(plan, "lens_sensor_mm_at_zero"));
}

TEST(SweepPlan, TooSlowActuatorSuggestsTheFrameRateItCanFollow) {
  ActuatorEnvelope a = roomy_voice_coil();
  a.max_speed_mm_s = 0.9;  // the thesis prototype 2's linear actuator
  const SweepPlan plan = plan_sweep(SweepRequest{}, a);
  EXPECT_TRUE(has_violation(plan, "speed"));
  // 0.9 / 0.01232 = 73.05 fps.
  EXPECT_TRUE(has_suggestion(plan, "73.05 fps")) << plan.suggestions.front();
  SweepRequest slower;
  slower.frame_rate_hz = 73.0;
  EXPECT_TRUE(plan_sweep(slower, a).feasible());
}

TEST(SweepPlan, TravelShorterThanTheSweepIsReported) {
  ActuatorEnvelope a = roomy_voice_coil();
  a.max_mm = 0.1;
  const SweepPlan plan = plan_sweep(SweepRequest{}, a);
  EXPECT_TRUE(has_violation(plan, "travel"));
  EXPECT_TRUE(has_suggestion(plan, "narrow the depth range"));
  // What the travel reaches, fed back, must fit the travel.
  SweepRequest narrowed;
  narrowed.z_min_m = 1.0 / reciprocal_dof(9.0, 1.4, 0.0044, 8.95 + 0.1 - 0.02).near_diopter;
  EXPECT_FALSE(has_violation(plan_sweep(narrowed, a), "travel"));
}

TEST(SweepPlan, TimeBudgetOffersGapsSplitsOrFasterFrames) {
  SweepRequest request;
  request.max_total_time_s = 0.05;  // 6 frames at 120 fps, the plan needs 17
  const SweepPlan plan = plan_sweep(request);
  EXPECT_TRUE(has_violation(plan, "time_budget"));
  EXPECT_TRUE(has_suggestion(plan, "split the range into 3 sweeps"));
  EXPECT_TRUE(has_suggestion(plan, "accept focus gaps"));
  EXPECT_TRUE(has_suggestion(plan, "raise the frame rate to 340 fps"));
}

TEST(SweepPlan, ExposureLongerThanFramePeriodIsAFrameRateViolation) {
  SweepRequest request;
  request.exposure_s = 0.02;
  EXPECT_TRUE(has_violation(plan_sweep(request), "frame_rate"));
  request.exposure_s = 0.004;
  EXPECT_TRUE(plan_sweep(request).feasible());
}

TEST(SweepPlan, ShallowRangeNeedsOneFrame) {
  SweepRequest request;
  request.z_min_m = 20.0;  // beyond the hyperfocal distance (13.15 m)
  const SweepPlan plan = plan_sweep(request);
  EXPECT_EQ(plan.frame_count, 1);
  EXPECT_LE(plan.frames[0].z_near_m, 20.0);
  EXPECT_EQ(plan.frames[0].z_far_m, kInf);
}

TEST(SweepPlan, RejectsNonsenseNamingTheParameter) {
  const auto expect_named = [](SweepRequest r, const std::string& name) {
    try {
      plan_sweep(r);
      ADD_FAILURE() << name;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(name), std::string::npos) << e.what();
    }
  };
  SweepRequest r;
  r.focal_length_mm = 0;
  expect_named(r, "focal_length_mm");
  r = {};
  r.z_min_m = 0.005;
  expect_named(r, "z_min_m");
  r = {};
  r.z_max_m = 0.3;
  expect_named(r, "z_max_m");
  r = {};
  r.frame_rate_hz = -1;
  expect_named(r, "frame_rate_hz");
  r = {};
  r.f_number = std::nan("");
  expect_named(r, "f_number");
  ActuatorEnvelope a;
  a.mm_per_unit = 0;
  EXPECT_THROW(plan_sweep(SweepRequest{}, a), std::invalid_argument);
}

TEST(SweepPlan, ClosedFormFrameCountMatchesThePlan) {
  for (double coc : {0.5, 1.0, 2.0, 7.0}) {
    for (double z_max : {kInf, 5.0, 0.6}) {
      SweepRequest request;
      request.coc_px = coc;
      request.z_max_m = z_max;
      EXPECT_EQ(sweep_frame_count(request), plan_sweep(request).frame_count) << coc << " " << z_max;
    }
  }
}

TEST(SweepPlan, TinyCircleOfConfusionIsCountedNotBuilt) {
  // 1e-4 px: c·N/f ≈ 3e-8, so the span is v(0.4 m) − f (eq 6.3–6.4 with k → 0) in steps of 2cN
  // (eq 6.11): about 336 000 frames. 1e-300 px: far beyond int, still finite as a double.
  SweepRequest request;
  request.coc_px = 1e-4;
  const double step_mm = 2 * 1e-4 * request.pixel_pitch_um * 1e-3 * request.f_number;
  const double span_mm = lens_sensor_for_focus_mm(request.focal_length_mm, 0.4) - request.focal_length_mm;
  EXPECT_NEAR(sweep_frame_count(request), span_mm / step_mm + 1, 2.0);
  request.coc_px = 1e-300;
  const double n = sweep_frame_count(request);
  EXPECT_TRUE(std::isfinite(n));
  EXPECT_GT(n, 1e290);
  // plan_sweep refuses before reserving anything (a reserve of that size would throw length_error
  // from std::vector or exhaust memory; the message names the count instead).
  request.max_frames = 1000;
  try {
    plan_sweep(request);
    FAIL() << "expected length_error";
  } catch (const std::length_error& e) {
    EXPECT_NE(std::string(e.what()).find("1000 allowed"), std::string::npos) << e.what();
  }
  request.coc_px = 1e-4;
  EXPECT_THROW(plan_sweep(request), std::length_error);
  request.max_frames = 400000;
  EXPECT_EQ(plan_sweep(request).frames.size(), static_cast<std::size_t>(sweep_frame_count(request)));
}

}  // namespace
}  // namespace psfcam::optics
