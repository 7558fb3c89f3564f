#include "psfcam/sim/renderer.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <numbers>
#include <opencv2/imgproc.hpp>

#include "psfcam/sim/psf.hpp"
#include "psfcam/sim/scene.hpp"
#include "psfcam/sim/sensor.hpp"
#include "sim_test_util.hpp"

namespace psfcam::sim {
namespace {

// A disk of diameter d px, area-integrated over each pixel with 64×64 samples: an independent
// reference for the renderer's open-aperture PSF.
cv::Mat reference_disk(double d, int radius) {
  cv::Mat k(2 * radius + 1, 2 * radius + 1, CV_64F, cv::Scalar(0));
  const int ss = 64;
  for (int y = 0; y < k.rows; ++y)
    for (int x = 0; x < k.cols; ++x)
      for (int sy = 0; sy < ss; ++sy)
        for (int sx = 0; sx < ss; ++sx) {
          const double px = x - radius - 0.5 + (sx + 0.5) / ss, py = y - radius - 0.5 + (sy + 0.5) / ss;
          if (px * px + py * py <= d * d / 4) k.at<double>(y, x) += 1;
        }
  k /= cv::sum(k)[0];
  cv::Mat f;
  k.convertTo(f, CV_32F);
  return f;
}

OpticalState state_for(const RigOptics& o, double focus_mm, cv::Size size) {
  OpticalState s;
  s.focus_start_mm = s.focus_end_mm =
      o.position_for_lens_sensor_mm(image_distance_mm(o.focal_length_mm, focus_mm));
  s.width = size.width;
  s.height = size.height;
  s.exposure_us = 8000;
  return s;
}

TEST(FrontoParallelPlane, RendersTextureConvolvedWithDiskPsfWithinTheNoise) {
  const auto rig = testing::rig("sim-lcos");
  const RigOptics optics = rig_optics_from_json(rig);
  const cv::Size size(96, 80);
  Scene scene = make_scene("plane", {{"depth_m", 1.0}, {"seed", 4}, {"texture", "strong"}}, optics, size);
  const cv::Mat texture = scene.layers[0].radiance.clone();
  const int margin = scene.margin_px;
  SceneRenderer renderer(std::move(scene), optics);
  const OpticalState st = state_for(optics, 1200.0, size);  // plane at 1 m, focus at 1.2 m
  const double blur = signed_blur_px(optics, st.focus_start_mm, 1000.0);
  ASSERT_LT(blur, -3.0);  // 1 m is nearer than the focus: in front of the focal plane, negative
  const cv::Mat signal = renderer.render_signal(st);

  cv::Mat expected;
  cv::filter2D(texture, expected, CV_32F, reference_disk(std::abs(blur), aperture_psf_radius_px(blur)));
  expected = expected(cv::Rect(margin, margin, size.width, size.height));
  // Noise-free: only the rasterisation differs (the renderer supersamples less than the reference).
  EXPECT_LT(cv::norm(signal, expected, cv::NORM_INF), 2e-3);

  // With sensor noise the residual is the sensor's noise: within 10 % of the model's σ (the sample
  // std over 7680 pixels has a relative error of ~1 %; σ varies with the local signal level).
  const SensorModel sensor = sensor_model_from_json(rig);
  ExposureSettings e;
  e.exposure_us = st.exposure_us;
  e.electrons_per_us = sensor.full_well_e / 10000.0;
  e.seed = 9;
  const cv::Mat frame = expose(signal, sensor, e);
  cv::Mat measured;
  frame.convertTo(measured, CV_32F,
                  1.0 / (sensor.max_dn() * e.electrons_per_us * e.exposure_us / sensor.full_well_e));
  cv::Scalar mean, sd;
  cv::meanStdDev(measured - expected, mean, sd);
  const double rel_level = cv::mean(expected)[0] * e.electrons_per_us * e.exposure_us / sensor.full_well_e;
  const double sigma =
      expected_noise_sigma(sensor, e, rel_level) / (e.electrons_per_us * e.exposure_us / sensor.full_well_e);
  EXPECT_NEAR(sd[0], sigma, 0.1 * sigma);
  EXPECT_NEAR(mean[0], 0.0, 3.0 * sigma / std::sqrt(static_cast<double>(size.area())) + 1e-4);
}

TEST(FrontoParallelPlane, FocusedPlaneIsTheSharpTexture) {
  const RigOptics optics = rig_optics_from_json(testing::rig("sim-lcos"));
  const cv::Size size(64, 48);
  Scene scene = make_scene("plane", {{"depth_m", 1.0}}, optics, size);
  const cv::Mat texture =
      scene.layers[0].radiance(cv::Rect(scene.margin_px, scene.margin_px, size.width, size.height)).clone();
  SceneRenderer renderer(std::move(scene), optics);
  const cv::Mat signal = renderer.render_signal(state_for(optics, 1000.0, size));
  EXPECT_LT(cv::norm(signal, texture, cv::NORM_INF), 1e-4);  // blur < 1/16 px → identity
}

// Two fronto-parallel layers: a dark near card over the left half of a bright far wall.
struct EdgeScene {
  RigOptics optics = rig_optics_from_json(testing::rig("sim-lcos"));
  cv::Size size{80, 40};
  double near_mm = 1300, far_mm = 1800;
  SceneRenderer make() const {
    Scene s;
    s.name = "edge";
    s.frame_size = size;
    s.margin_px = 40;
    const cv::Size c = s.canvas_size();
    Layer wall;
    wall.radiance = cv::Mat(c, CV_32F, cv::Scalar(1.0f));
    wall.alpha = cv::Mat(c, CV_32F, cv::Scalar(1.0f));
    wall.constant_depth_mm = far_mm;
    Layer card;
    card.radiance = cv::Mat(c, CV_32F, cv::Scalar(0.1f));
    card.alpha = cv::Mat(c, CV_32F, cv::Scalar(0.0f));
    card.alpha(cv::Rect(0, 0, s.margin_px + size.width / 2, c.height)).setTo(1.0f);
    card.constant_depth_mm = near_mm;
    s.layers = {wall, card};
    return SceneRenderer(std::move(s), optics);
  }
};

TEST(OcclusionEdge, BlurredForegroundSpreadsOverTheBackground) {
  EdgeScene e;
  SceneRenderer r = e.make();
  const OpticalState st = state_for(e.optics, e.far_mm, e.size);  // wall sharp, card blurred
  const double b = std::abs(signed_blur_px(e.optics, st.focus_start_mm, e.near_mm));
  ASSERT_GT(b, 20.0);
  const cv::Mat row = r.render_signal(st).row(e.size.height / 2);
  const int edge = e.size.width / 2;
  // Wall pixels within the card's blur radius are darkened by the card's blurred coverage…
  EXPECT_LT(row.at<float>(0, edge + 2), 0.8f);
  // …and the card itself is lightened near the edge (its blurred alpha is < 1 there).
  EXPECT_GT(row.at<float>(0, edge - 2), 0.2f);
  // Far from the edge (beyond b/2) both are their own radiance.
  EXPECT_NEAR(row.at<float>(0, edge + static_cast<int>(b / 2) + 2), 1.0f, 1e-3);
}

TEST(OcclusionEdge, SharpForegroundIsNotOverlaidByTheBlurredBackground) {
  EdgeScene e;
  SceneRenderer r = e.make();
  const OpticalState st = state_for(e.optics, e.near_mm, e.size);  // card sharp, wall blurred
  const cv::Mat row = r.render_signal(st).row(e.size.height / 2);
  const int edge = e.size.width / 2;
  // The in-focus card keeps its radiance right up to its edge: no background shine-through.
  for (int x = 0; x < edge - 1; ++x) EXPECT_NEAR(row.at<float>(0, x), 0.1f, 2e-3) << "x=" << x;
  // The wall beside the edge is seen through the whole aperture (the cone converging on an in-focus
  // point beside the card passes it): the wall's own radiance, so the edge is a one-pixel step.
  for (int x = edge + 1; x < e.size.width; ++x) EXPECT_NEAR(row.at<float>(0, x), 1.0f, 2e-3) << "x=" << x;
}

// A linearly fading flare of length L has its centroid at L/3 along its direction
// (∫t(1−t)dt / ∫(1−t)dt over 0..1); bilinear splats keep the first moment exact.
TEST(LensAberration, FlareKernelHasUnitEnergyAndItsCentroidAtAThirdOfItsLength) {
  RigOptics o;
  o.aberration_coma_px = 6.0;
  o.aberration_coma_angle_deg = 30.0;
  const cv::Mat k = lens_aberration_kernel(o);
  ASSERT_EQ(k.rows % 2, 1);
  EXPECT_NEAR(cv::sum(k)[0], 1.0, 1e-5);
  const cv::Moments m = cv::moments(k);
  const double c = k.rows / 2;
  EXPECT_NEAR(m.m10 / m.m00 - c, 2.0 * std::cos(std::numbers::pi / 6), 0.02);
  EXPECT_NEAR(m.m01 / m.m00 - c, -2.0 * std::sin(std::numbers::pi / 6), 0.02);  // 30° is up the screen
}

TEST(LensAberration, IdealLensIsTheUnitKernelAndTheCoreIsAGaussian) {
  RigOptics o;
  EXPECT_FALSE(o.has_aberration());
  const cv::Mat unit = lens_aberration_kernel(o);
  ASSERT_EQ(unit.total(), 1u);
  EXPECT_FLOAT_EQ(unit.at<float>(0, 0), 1.0f);
  o.aberration_blur_px = 1.5;
  const cv::Mat g = lens_aberration_kernel(o);
  const cv::Moments m = cv::moments(g);
  // pixel integration adds the box's variance, 1/12 px²
  EXPECT_NEAR(m.mu20 / m.m00, 1.5 * 1.5 + 1.0 / 12.0, 0.02);
  EXPECT_NEAR(m.mu02 / m.m00, 1.5 * 1.5 + 1.0 / 12.0, 0.02);
}

TEST(LensAberration, RigFieldsAreValidatedByName) {
  auto rig = testing::rig("sim-lcos");
  rig["optics"]["aberration"] = {{"coma_px", -1.0}};
  try {
    (void)rig_optics_from_json(rig);
    FAIL() << "a negative flare length was accepted";
  } catch (const SimError& e) {
    EXPECT_EQ(e.field(), "optics.aberration.coma_px");
  }
  rig["optics"]["aberration"] = {{"astigmatism", 2.0}};
  try {
    (void)rig_optics_from_json(rig);
    FAIL() << "an unknown aberration field was accepted";
  } catch (const SimError& e) {
    EXPECT_EQ(e.field(), "optics.aberration.astigmatism");
  }
}

// The lens PSF applies after defocus: the aberrated frame is the ideal frame convolved with L.
TEST(LensAberration, AberratedFrameIsTheIdealFrameConvolvedWithTheLensKernel) {
  auto rig = testing::rig("sim-lcos");
  const RigOptics ideal = rig_optics_from_json(rig);
  rig["optics"]["aberration"] = {{"coma_px", 5.0}, {"coma_angle_deg", 120.0}, {"blur_px", 0.8}};
  const RigOptics aberrated = rig_optics_from_json(rig);
  const cv::Size size(96, 80);
  const nlohmann::json params = {{"depth_m", 1.0}, {"seed", 4}, {"texture", "strong"}};
  SceneRenderer a(make_scene("plane", params, ideal, size), ideal);
  SceneRenderer b(make_scene("plane", params, aberrated, size), aberrated);
  const OpticalState st = state_for(ideal, 1200.0, size);
  const cv::Mat sharp_lens = a.render_signal(st);
  const cv::Mat soft_lens = b.render_signal(st);
  cv::Mat k;
  cv::flip(lens_aberration_kernel(aberrated), k, -1);
  cv::Mat expected;
  cv::filter2D(sharp_lens, expected, CV_32F, k, cv::Point(-1, -1), 0.0, cv::BORDER_REPLICATE);
  const cv::Rect inner(12, 12, size.width - 24,
                       size.height - 24);  // the canvas margin differs from the frame's edge
  EXPECT_LT(cv::norm(soft_lens(inner), expected(inner), cv::NORM_INF), 1e-4);
  EXPECT_GT(cv::norm(soft_lens(inner), sharp_lens(inner), cv::NORM_INF), 1e-2);  // and the flare shows
}

TEST(AperturePsf, PositiveBlurRotatesThePatternHalfATurn) {
  cv::Mat pattern(4, 4, CV_32F, cv::Scalar(0));
  pattern.at<float>(0, 0) = 1;  // one open cell, top left
  cv::Mat front = defocus_psf(pattern, -16, -16), behind = defocus_psf(pattern, 16, 16);
  cv::Point pf, pb;
  cv::minMaxLoc(front, nullptr, nullptr, nullptr, &pf);
  cv::minMaxLoc(behind, nullptr, nullptr, nullptr, &pb);
  const int c = front.rows / 2;
  EXPECT_LT(pf.x, c);
  EXPECT_LT(pf.y, c);
  EXPECT_GT(pb.x, c);
  EXPECT_GT(pb.y, c);
  EXPECT_NEAR(cv::sum(front)[0], 1.0, 1e-5);
}

TEST(AperturePsf, LcosTransmittanceFollowsFillFactorAndContrast) {
  cv::Mat p = (cv::Mat_<float>(1, 2) << 0.0f, 1.0f);
  p = cv::repeat(p, 2, 1);
  const cv::Mat t = lcos_transmittance(p, 0.92, 221.0);
  EXPECT_NEAR(t.at<float>(0, 0), 0.92 / 221.0, 1e-6);
  EXPECT_NEAR(t.at<float>(0, 1), 0.92, 1e-6);
}

TEST(AperturePsf, SweepPsfIsTheTimeAverageOfInstantaneousPsfs) {
  // A sweep from -8 to +8 px contains the focused instant: its peak is far above a static 8 px disk.
  const cv::Mat sweep = defocus_psf(cv::Mat(), -8, 8), fixed = defocus_psf(cv::Mat(), 8, 8);
  double ps, pf;
  cv::minMaxLoc(sweep, nullptr, &ps);
  cv::minMaxLoc(fixed, nullptr, &pf);
  EXPECT_GT(ps, 3 * pf);
  EXPECT_NEAR(cv::sum(sweep)[0], 1.0, 1e-5);
}

TEST(TiltedPlane, BlurVariesSmoothlyAcrossDepthLevels) {
  const RigOptics optics = rig_optics_from_json(testing::rig("sim-lcos"));
  const cv::Size size(128, 32);
  // 0.8–0.9 m: blur 0 → ~11 px across the frame, small enough for texture to remain at the far end.
  Scene scene = make_scene("tilted_plane", {{"texture", "pink"}, {"far_m", 0.9}}, optics, size);
  SceneRenderer r(std::move(scene), optics);
  const OpticalState st = state_for(optics, 800.0, size);
  const cv::Mat signal = r.render_signal(st);
  EXPECT_GT(r.last_level_count(), 5);
  // Blur grows left to right: local contrast (gradient energy) falls monotonically per quarter.
  cv::Mat gx;
  cv::Sobel(signal, gx, CV_32F, 1, 0);
  double prev = 1e9;
  for (int q = 0; q < 4; ++q) {
    const double e = cv::norm(gx(cv::Rect(q * 32, 0, 32, 32)));
    EXPECT_LT(e, prev) << "quarter " << q;
    prev = e;
  }
  const FrameTruth t = r.truth(st);
  EXPECT_NEAR(t.blur_px.at<float>(16, 0), 0.0, 0.5);
  EXPECT_GT(t.blur_px.at<float>(16, 127), 8.0);
}

}  // namespace
}  // namespace psfcam::sim
