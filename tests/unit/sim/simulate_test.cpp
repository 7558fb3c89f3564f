#include "psfcam/sim/simulate.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <opencv2/imgproc.hpp>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/sim/rig_model.hpp"
#include "psfcam/sim/rig_renderer.hpp"
#include "sim_test_util.hpp"

namespace psfcam::sim {
namespace {

const nlohmann::json kSmall = {{"width", 96}, {"height", 72}};

nlohmann::json small(nlohmann::json extra = nlohmann::json::object()) {
  nlohmann::json p = kSmall;
  for (auto it = extra.begin(); it != extra.end(); ++it) p[it.key()] = it.value();
  return p;
}

TEST(SimulateSession, IsDeterministicForASeed) {
  const auto rig = testing::rig("sim-lcos");
  const auto a = simulate("staircase", "coded_pair", rig, small({{"seed", 3}}));
  const auto b = simulate("staircase", "coded_pair", rig, small({{"seed", 3}}));
  const auto c = simulate("staircase", "coded_pair", rig, small({{"seed", 4}}));
  ASSERT_EQ(a.frames.size(), 2u);
  for (std::size_t i = 0; i < a.frames.size(); ++i)
    EXPECT_EQ(cv::norm(a.frames[i], b.frames[i], cv::NORM_INF), 0.0);
  EXPECT_GT(cv::norm(a.frames[0], c.frames[0], cv::NORM_L1), 0.0);
}

TEST(SimulateSession, WritesFramesMetaAndTruth) {
  const auto dir = std::filesystem::temp_directory_path() / ("psfcam-sim-test-" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  const auto result = simulate_session("staircase", "coded_pair", testing::rig("sim-lcos"), small(), dir);
  const auto frames = imageio::read_tiff(dir / "frames.tif");
  ASSERT_EQ(frames.size(), 2u);
  EXPECT_EQ(frames[0].type(), CV_16UC1);
  EXPECT_EQ(frames[0].cols, 96);
  std::ifstream in(dir / "meta.json");
  const auto meta = nlohmann::json::parse(in);
  EXPECT_EQ(meta["format"], "psfcam-session/1");
  EXPECT_EQ(meta["status"], "complete");
  ASSERT_EQ(meta["frames"].size(), 2u);
  for (const char* key : {"index", "sequence", "sensor_timestamp_ns", "host_monotonic_ns", "host_realtime_ns",
                          "commanded_position_mm", "measured_position_mm", "focus_distance_m",
                          "aperture_pattern", "diffuser_in", "exposure_us", "gain_db"})
    EXPECT_TRUE(meta["frames"][0].contains(key)) << key;
  EXPECT_EQ(meta["frames"][0]["aperture_pattern"], "A");
  EXPECT_EQ(meta["frames"][1]["aperture_pattern"], "B");
  EXPECT_TRUE(meta["apertures"]["A"]["pattern"].is_array());
  // Default coded pair: circular apertures focused at the nearest step (0.8 m).
  EXPECT_NEAR(meta["frames"][0]["focus_distance_m"].get<double>(), 0.8, 1e-6);
  for (const char* f : {"sharp.tif", "depth.tif", "blur.tif", "truth.json"})
    EXPECT_TRUE(std::filesystem::exists(dir / "truth" / f)) << f;
  const auto depth = imageio::read_tiff(dir / "truth" / "depth.tif");
  ASSERT_EQ(depth.size(), 1u);
  double lo, hi;
  cv::minMaxLoc(depth[0], &lo, &hi);
  EXPECT_NEAR(lo, 0.8, 1e-4);
  EXPECT_NEAR(hi, 1.8, 1e-4);
  EXPECT_EQ(imageio::read_tiff(dir / "truth" / "blur.tif").size(), 2u);
  EXPECT_EQ(result["truth"]["scene"], "staircase");
  std::filesystem::remove_all(dir);
}

TEST(SimulateSession, SmallerApertureOfThePairCollectsLessLight) {
  const auto s = simulate("plane", "coded_pair", testing::rig("sim-lcos"), small({{"noise", "none"}}));
  // Radius ratio 1.5 → area ratio 2.25.
  EXPECT_NEAR(cv::mean(s.signal[0])[0] / cv::mean(s.signal[1])[0], 2.25, 0.05);
}

TEST(SweepSession, InFocusIndexTruthPointsAtTheSharpestFrame) {
  const auto s =
      simulate("plane", "sweep", testing::rig("sim-voicecoil"), small({{"noise", "none"}, {"depth_m", 0.2}}));
  ASSERT_GE(s.frames.size(), 5u);
  const float idx = s.index.at<float>(36, 48);
  ASSERT_TRUE(std::isfinite(idx));
  // The sharpest frame (largest Laplacian energy of the noise-free signal) is the truth's index.
  int sharpest = -1;
  double best = -1;
  for (std::size_t i = 0; i < s.signal.size(); ++i) {
    cv::Mat lap;
    cv::Laplacian(s.signal[i], lap, CV_32F);
    const double e = cv::norm(lap);
    if (e > best) {
      best = e;
      sharpest = static_cast<int>(i);
    }
  }
  EXPECT_LE(std::abs(sharpest - idx), 1.0);
  // Frames sample focus from near to far: the frame-0 focus distance is the nearest.
  EXPECT_LT(s.meta["frames"][0]["focus_distance_m"].get<double>(),
            s.meta["frames"][s.frames.size() - 1]["focus_distance_m"].get<double>());
}

// The truth for a stabilised result: on frame r's grid each pixel follows one scene point. A
// shaken staircase's map must then be the still camera's map moved by frame r's shake (the
// shake is a pure translation here), while the per-frame-grid `index` mixes scene points.
TEST(SweepSession, InFocusIndexOnAReferenceFrameFollowsTheShake) {
  const nlohmann::json base = small({{"noise", "none"}, {"texture", "strong"}});
  nlohmann::json shaken_params = base;
  shaken_params["shake_px"] = 1.5;
  const auto still = simulate("staircase", "sweep", testing::rig("sim-voicecoil"), base);
  const auto shaken = simulate("staircase", "sweep", testing::rig("sim-voicecoil"), shaken_params);
  EXPECT_EQ(
      cv::norm(in_focus_index_in_frame(still, 3), still.index, cv::NORM_INF, still.index == still.index),
      0.0);
  const int ref = static_cast<int>(shaken.frames.size()) / 2;
  const auto& m = shaken.truth["frames"][static_cast<std::size_t>(ref)]["shake"];
  const int dx = static_cast<int>(std::lround(m[0][2].get<double>()));
  const int dy = static_cast<int>(std::lround(m[1][2].get<double>()));
  ASSERT_GT(std::abs(dx) + std::abs(dy), 1);  // the reference frame has moved
  const cv::Mat carried = in_focus_index_in_frame(shaken, ref);
  int compared = 0, agree = 0, agree_own_grid = 0;
  for (int y = 12; y < still.index.rows - 12; ++y)
    for (int x = 12; x < still.index.cols - 12; ++x) {
      const int sx = x - dx, sy = y - dy;  // the still camera's pixel showing the same point
      if (sx < 0 || sy < 0 || sx >= still.index.cols || sy >= still.index.rows) continue;
      const float want = still.index.at<float>(sy, sx), got = carried.at<float>(y, x);
      if (!std::isfinite(want) || !std::isfinite(got)) continue;
      ++compared;
      agree += std::abs(got - want) <= 0.5f;
      agree_own_grid += std::abs(shaken.index.at<float>(y, x) - want) <= 0.5f;
    }
  ASSERT_GT(compared, 1000);
  // Sub-pixel shake and the nearest-pixel carry leave a pixel of disagreement at each step edge.
  EXPECT_GT(static_cast<double>(agree) / compared, 0.9);
  EXPECT_LT(agree_own_grid, agree);
}

TEST(DiffusionPair, DiffusedFrameIsTheClearFrameConvolvedWithTheDiffusionKernel) {
  // Prop. 5.2.2: P2 = P1 ⊗ D_r, whatever the lens PSF. One card (constant Z behind the diffuser).
  const auto s =
      simulate("cards", "diffusion_pair", testing::rig("sim-lcos"),
               small({{"noise", "none"}, {"cards", 1}, {"gap_mm", 2.0}, {"diffuser_transmittance", 1.0}}));
  ASSERT_EQ(s.frames.size(), 2u);
  ASSERT_EQ(s.diffusion_px.size(), 1u);
  const double r = s.diffusion_px[0].at<float>(36, 48);
  // eq 5.3 at the centre: r = V/(Z+U)·Z·tan20° / pitch with Z = 2 mm, U = 500 mm.
  const double v = s.truth["frames"][1]["lens_sensor_mm"].get<double>();
  EXPECT_NEAR(r, v / 502.0 * 2.0 * std::tan(20.0 * M_PI / 180.0) / 0.01, 1e-3);
  cv::Mat predicted;
  const int k = static_cast<int>(std::ceil(4 * r));
  cv::GaussianBlur(s.signal[0], predicted, cv::Size(2 * k + 1, 2 * k + 1), r, r, cv::BORDER_REFLECT);
  // Interior only (the clear frame lacks the light from beyond its border); the field angle changes
  // r by < 0.2 % over this small frame, so the residual is the Gaussian's sampling (erf vs point).
  const cv::Rect inner(k, k, 96 - 2 * k, 72 - 2 * k);
  EXPECT_LT(cv::norm(s.signal[1](inner), predicted(inner), cv::NORM_INF), 4e-3);
  EXPECT_GT(cv::norm(s.signal[1](inner), s.signal[0](inner), cv::NORM_INF), 2e-2);  // it did diffuse
}

TEST(SweepTruth, AMovingObjectsPassageIsNotTakenForAFocusCrossing) {
  // Balls cross each pixel in one or two frames. The blur there jumps between the wall's and the
  // ball's (+130 → −4 px); interpolating that sign change put the in-focus index where neither
  // surface was in focus. Every crossing in the truth must lie between two frames within a few
  // sweep steps of focus, and every integer index at a frame within the circle of confusion.
  const auto s = simulate("balls", "sweep", testing::rig("sim-voicecoil"), small({{"noise", "none"}}));
  const int n = static_cast<int>(s.blur_px.size());
  ASSERT_GT(n, 10);
  const double coc = s.meta["rig"]["optics"].value("coc_px", 2.0);
  int checked = 0, passages = 0;
  for (int y = 0; y < s.index.rows; ++y)
    for (int x = 0; x < s.index.cols; ++x) {
      const float t = s.index.at<float>(y, x);
      // A pixel some ball passes: the blur jumps by more than 50 px between two frames.
      for (int i = 0; i + 1 < n; ++i)
        if (std::abs(s.blur_px[i + 1].at<float>(y, x) - s.blur_px[i].at<float>(y, x)) > 50.0f) {
          ++passages;
          break;
        }
      if (std::isnan(t)) continue;
      const int i0 = std::min(n - 1, static_cast<int>(std::floor(t))), i1 = std::min(n - 1, i0 + 1);
      const double b0 = std::abs(s.blur_px[i0].at<float>(y, x)), b1 = std::abs(s.blur_px[i1].at<float>(y, x));
      if (t == std::floor(t))
        EXPECT_LE(b0, coc + 1e-6) << y << "," << x;
      else
        EXPECT_LE(std::max(b0, b1), 20.0) << y << "," << x << " index " << t;  // steps are ~4 px here
      ++checked;
    }
  EXPECT_GT(passages, 100);  // the scene does move over many pixels
  EXPECT_GT(checked, s.index.rows * s.index.cols / 2);
}

TEST(Cards, OnARigWithoutADiffuserSpreadOverTheDepthRange) {
  // The focal-sweep rig has no diffuser: the five cards lie evenly from far_m (card 0, the whole
  // frame behind) to near_m, in metres from the lens, and the sweep spans them.
  const auto s = simulate("cards", "sweep", testing::rig("sim-voicecoil"),
                          small({{"noise", "none"}, {"near_m", 0.2}, {"far_m", 0.4}}));
  EXPECT_EQ(s.truth["depth_units"], "m from the lens");
  EXPECT_GT(s.frames.size(), 10u);
  ASSERT_EQ(s.depth.size(), 1u);
  const cv::Mat& z = s.depth[0];
  EXPECT_NEAR(z.at<float>(0, 0), 0.4, 1e-4);                            // upper left: only card 0 is there
  EXPECT_NEAR(z.at<float>(71, 95), 0.2, 1e-4);                          // lower right: the top card
  EXPECT_NEAR(z.at<float>(72 * 2 / 6 + 2, 96 * 2 / 6 + 2), 0.3, 1e-4);  // inside card 2's corner
  double lo = 0, hi = 0;
  cv::minMaxLoc(z, &lo, &hi);
  EXPECT_NEAR(lo, 0.2, 1e-4);
  EXPECT_NEAR(hi, 0.4, 1e-4);
}

TEST(RigRenderer, PreparedStatesRenderTheSameFramesAsColdOnes) {
  auto rig = testing::rig("sim-voicecoil");
  rig["optics"]["width"] = 64;
  rig["optics"]["height"] = 48;
  const auto renderer = make_rig_renderer(rig);
  OpticalState st;
  st.width = 64;
  st.height = 48;
  st.focus_start_mm = 0.1;
  st.focus_end_mm = 0.12;
  st.frame_index = 7;
  const cv::Mat cold = renderer->render(st);
  renderer->prepare({st});
  EXPECT_EQ(cv::norm(cold, renderer->render(st), cv::NORM_INF), 0.0);
  st.frame_index = 8;  // fresh noise on the cached image
  EXPECT_GT(cv::norm(cold, renderer->render(st), cv::NORM_L1), 0.0);
}

// The live actuator runs at an arbitrary phase to the frame clock: a frame between two prepared
// states is blended from them. The blend must be closer to the exact render than either neighbour
// (first-order interpolation; its error is second order in the focus offset).
TEST(RigRenderer, StatesBetweenPreparedNeighboursAreBlendedCloseToTheExactRender) {
  auto rig = testing::rig("sim-voicecoil");
  rig["optics"]["width"] = 64;
  rig["optics"]["height"] = 48;
  rig["scene"]["noise"] = "none";
  auto state = [](double start, double end) {
    OpticalState st;
    st.width = 64;
    st.height = 48;
    st.focus_start_mm = start;
    st.focus_end_mm = end;
    return st;
  };
  const OpticalState a = state(0.10, 0.12), b = state(0.12, 0.14), mid = state(0.11, 0.13);
  const auto live = make_rig_renderer(rig);
  live->prepare({a, b});
  cv::Mat fa, fb, fm, exact;
  live->render(a).convertTo(fa, CV_64F);
  live->render(b).convertTo(fb, CV_64F);
  live->render(mid).convertTo(fm, CV_64F);
  EXPECT_EQ(live->stats()["interpolated"], 1);
  make_rig_renderer(rig)->render(mid).convertTo(exact, CV_64F);  // a cold renderer renders it exactly
  const double step = cv::norm(fa, fb, cv::NORM_L1);
  ASSERT_GT(step, 0.0);  // the neighbours differ, so the test can tell a blend from a copy
  EXPECT_LE(cv::norm(fm, 0.5 * (fa + fb), cv::NORM_INF), 1.0);  // the blend (1 LSB of rounding)
  EXPECT_LT(cv::norm(fm, exact, cv::NORM_L1), 0.25 * step);
  EXPECT_LT(cv::norm(fm, exact, cv::NORM_L1), cv::norm(fa, exact, cv::NORM_L1));
  // Outside the prepared range nothing is blended: the state is rendered exactly.
  const cv::Mat far = live->render(state(0.30, 0.32));
  EXPECT_EQ(live->stats()["interpolated"], 1);
  EXPECT_EQ(cv::norm(far, make_rig_renderer(rig)->render(state(0.30, 0.32)), cv::NORM_INF), 0.0);
}

TEST(SimulateSession, RejectsUnknownSceneNamingTheField) {
  try {
    simulate("teapot", "sweep", testing::rig("sim-voicecoil"), small());
    FAIL() << "no exception";
  } catch (const SimError& e) {
    EXPECT_EQ(e.field(), "scene");
  }
}

}  // namespace
}  // namespace psfcam::sim
