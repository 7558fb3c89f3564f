#include "psfcam/optics/thin_lens.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <stdexcept>

namespace psfcam::optics {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

TEST(ThinLens, ImageDistanceSatisfiesLensLaw) {
  const double u = image_distance_mm(9.0, 400.0);
  EXPECT_NEAR(1.0 / 9.0, 1.0 / u + 1.0 / 400.0, 1e-15);
  EXPECT_DOUBLE_EQ(image_distance_mm(9.0, kInf), 9.0);
  // Symmetric point: object at 2f images at 2f.
  EXPECT_NEAR(image_distance_mm(50.0, 100.0), 100.0, 1e-12);
}

TEST(ThinLens, FocusDistanceInvertsImageDistance) {
  for (double z_m : {0.05, 0.4, 1.2, 7.5, 300.0}) {
    const double u = image_distance_mm(9.0, z_m * 1e3);
    // z = f·u/(u − f) loses digits in u − f: relative error ~ eps·u/(u − f) ≈ eps·z/f; allow 10×.
    EXPECT_NEAR(focus_distance_m(9.0, u), z_m, z_m * 2.2e-15 * (z_m * 1e3 / 9.0)) << z_m;
    EXPECT_DOUBLE_EQ(lens_sensor_for_focus_mm(9.0, z_m), u);
  }
  EXPECT_EQ(focus_distance_m(9.0, 9.0), kInf);
  EXPECT_EQ(focus_distance_m(9.0, 8.5), kInf);
}

TEST(ThinLens, RejectsNonsense) {
  EXPECT_THROW(image_distance_mm(0.0, 400.0), std::invalid_argument);
  EXPECT_THROW(image_distance_mm(9.0, 9.0), std::invalid_argument);
  EXPECT_THROW(focus_distance_m(-1.0, 9.1), std::invalid_argument);
  EXPECT_THROW(hyperfocal_distance_m(9.0, 0.0, 0.0044), std::invalid_argument);
  EXPECT_THROW(depth_of_field_m(9.0, 1.4, 0.0044, 0.005), std::invalid_argument);
  try {
    image_distance_mm(9.0, 5.0);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("object_distance_mm"), std::string::npos);
  }
}

TEST(ThinLens, HyperfocalMatchesClosedForm) {
  // f²/(Nc) = 81 / (1.4 · 0.0044) mm = 13.149 m for the thesis prototype.
  EXPECT_NEAR(hyperfocal_distance_m(9.0, 1.4, 0.0044), 81.0 / (1.4 * 0.0044) * 1e-3, 1e-12);
  EXPECT_EQ(depth_of_field_m(9.0, 1.4, 0.0044, 14.0), kInf);
  EXPECT_EQ(dof_limits_m(9.0, 1.4, 0.0044, 13.16).far_m, kInf);  // exact hyperfocal f²/(Nc) + f = 13.158 m
  EXPECT_LT(dof_limits_m(9.0, 1.4, 0.0044, 13.15).far_m, kInf);
}

TEST(ThinLens, DofLimitsHaveBlurEqualToCircleOfConfusion) {
  // The exact limits are where the geometric blur diameter equals c (the definition of DOF).
  const double f = 9.0, n = 1.4, pitch_um = 2.2, coc_mm = 2 * pitch_um * 1e-3;
  for (double z_m : {0.4, 1.0, 3.0}) {
    const DofLimits limits = dof_limits_m(f, n, coc_mm, z_m);
    const double u = lens_sensor_for_focus_mm(f, z_m);
    EXPECT_NEAR(blur_diameter_px(f, n, pitch_um, u, limits.near_m), -2.0, 1e-9) << z_m;
    EXPECT_NEAR(blur_diameter_px(f, n, pitch_um, u, limits.far_m), 2.0, 1e-9) << z_m;
  }
}

TEST(ThinLens, ApproximateDofAgreesWithExactLimitsWhenFocalLengthIsSmall) {
  // eq 2.2 replaces (z − f) by z, so its relative error is of order f/z; allow 2·f/z.
  const double f = 50.0, n = 2.8, coc_mm = 0.01;
  for (double z_m : {0.5, 1.0, 2.0, 5.0, 20.0}) {
    const DofLimits limits = dof_limits_m(f, n, coc_mm, z_m);
    const double exact_m = limits.far_m - limits.near_m;
    const double approx_m = depth_of_field_m(f, n, coc_mm, z_m);
    EXPECT_NEAR(approx_m, exact_m, exact_m * 2 * f / (z_m * 1e3)) << z_m;
    EXPECT_LT(limits.near_m, z_m);
    EXPECT_GT(limits.far_m, z_m);
  }
}

TEST(ThinLens, ReciprocalDofIsSymmetricWithWidthTwoUcOverA) {
  const double f = 9.0, n = 1.4, c = 0.0044, u = 9.1;
  const ReciprocalDof dof = reciprocal_dof(f, n, c, u);
  const double aperture_mm = f / n;
  EXPECT_NEAR(dof.width_diopter(), 2 * c / (aperture_mm * u) * 1e3, 1e-12);  // eq 6.3–6.4
  EXPECT_NEAR(dof.near_diopter - dof.focus_diopter, dof.focus_diopter - dof.far_diopter, 1e-12);
  EXPECT_NEAR(1.0 / dof.focus_diopter, focus_distance_m(f, u), 1e-12);
  EXPECT_NEAR(reciprocal_dof_half_width_diopter(f, n, c, u), dof.width_diopter() / 2, 1e-15);
}

TEST(ThinLens, BlurSignFollowsFocalPlaneSide) {
  const double f = 50.0, n = 2.0, pitch_um = 10.0;
  const double u = lens_sensor_for_focus_mm(f, 1.2);
  EXPECT_NEAR(blur_diameter_px(f, n, pitch_um, u, 1.2), 0.0, 1e-9);
  EXPECT_GT(blur_diameter_px(f, n, pitch_um, u, 1.8), 0.0);  // behind the focal plane
  EXPECT_LT(blur_diameter_px(f, n, pitch_um, u, 0.8), 0.0);  // in front
  // Closed form for a point at infinity: b = A·(u − f)/f.
  EXPECT_NEAR(blur_diameter_px(f, n, pitch_um, u, kInf), (f / n) * (u - f) / f / (pitch_um * 1e-3), 1e-9);
}

}  // namespace
}  // namespace psfcam::optics
