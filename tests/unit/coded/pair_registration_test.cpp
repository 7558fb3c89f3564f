// The coded pair's default path (register_pair = true): the shipped bank's pair-A/B have their light
// on opposite diagonals, so the two images of a point at blur b are shifted against each other by
// about 0.4·b px per axis. That disparity is the depth signal; a registration that removed it would
// turn every blur into "no blur". The shift between the pair is estimated jointly with depth
// (estimate_pair_shift), so only a shift common to all depths is taken out.
//
// Scenes: the simulator's fronto-parallel plane through pair-A/B (focus 1.2 m, f/7.25, 50 mm,
// 10 µm pixels: the staircase rig), thesis noise protocol (σ = 0.005 on normalised images).

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <opencv2/core.hpp>
#include <vector>

#include "staircase_experiment.hpp"

namespace st = psfcam::testing::staircase;
using namespace psfcam::pipeline::coded;
using psfcam::pipeline::PipelineError;

namespace {

constexpr double kSigma = 0.005;

struct Pair {
  cv::Mat a, b, ta, tb, truth;  // images, transmittances, true blur of A (px)
};

// The plane at depth_m through pair-A/B, each image normalised by its aperture's throughput and
// given its own noise.
Pair plane_pair(double depth_m, int seed) {
  st::Setup setup;
  const nlohmann::json rig = st::rig(setup);
  const nlohmann::json params = {{"width", 160},
                                 {"height", 160},
                                 {"seed", seed},
                                 {"texture", "strong"},
                                 {"noise", "none"},
                                 {"aperture_a", st::bank_file("pair-A.json")},
                                 {"aperture_b", st::bank_file("pair-B.json")},
                                 {"focus_m", 1.2},
                                 {"depth_m", depth_m}};
  const auto session = psfcam::sim::simulate("plane", "coded_pair", rig, params);
  Pair p;
  p.ta = st::aperture_transmittance(params["aperture_a"]);
  p.tb = st::aperture_transmittance(params["aperture_b"]);
  cv::RNG rng(static_cast<std::uint64_t>(seed) * 31u + 7u);
  for (int i = 0; i < 2; ++i) {
    const cv::Mat& t = i == 0 ? p.ta : p.tb;
    const double throughput = cv::mean(t)[0] * 4.0 / std::numbers::pi;  // as staircase_experiment.hpp
    cv::Mat img, noise(session.signal[i].size(), CV_32F);
    session.signal[i].convertTo(img, CV_32F, 1.0 / throughput);
    rng.fill(noise, cv::RNG::NORMAL, 0.0, kSigma);
    (i == 0 ? p.a : p.b) = img + noise;
  }
  p.truth = session.blur_px[0];
  return p;
}

// Image content moved by +t (out(x) = in(x − t)), exact for sub-pixel t: a phase ramp on the DFT
// (the image wraps around; the scored region and the search crop stay inside).
cv::Mat moved_by(const cv::Mat& in, cv::Point2d t) {
  cv::Mat spectrum;
  cv::dft(in, spectrum, cv::DFT_COMPLEX_OUTPUT);
  for (int y = 0; y < in.rows; ++y) {
    const double fy = (y <= in.rows / 2 ? y : y - in.rows) / static_cast<double>(in.rows);
    auto* row = spectrum.ptr<cv::Vec2f>(y);
    for (int x = 0; x < in.cols; ++x) {
      const double fx = (x <= in.cols / 2 ? x : x - in.cols) / static_cast<double>(in.cols);
      const double ph = -2.0 * std::numbers::pi * (fx * t.x + fy * t.y);
      const double c = std::cos(ph), s = std::sin(ph);
      const cv::Vec2f v = row[x];
      row[x] = cv::Vec2f(static_cast<float>(v[0] * c - v[1] * s), static_cast<float>(v[0] * s + v[1] * c));
    }
  }
  cv::Mat out;
  cv::idft(spectrum, out, cv::DFT_REAL_OUTPUT | cv::DFT_SCALE);
  return out;
}

// Fraction of inner pixels whose blur is within 1 px of the truth, and the median error.
struct BlurScore {
  double within_1px = 0, median_error = 0;
};

BlurScore score(const cv::Mat& value, const cv::Mat& truth, int border) {
  std::vector<double> e;
  for (int y = border; y < value.rows - border; ++y)
    for (int x = border; x < value.cols - border; ++x)
      e.push_back(value.at<float>(y, x) - truth.at<float>(y, x));
  BlurScore s;
  s.within_1px =
      std::count_if(e.begin(), e.end(), [](double d) { return std::abs(d) <= 1.0; }) / double(e.size());
  std::nth_element(e.begin(), e.begin() + e.size() / 2, e.end());
  s.median_error = e[e.size() / 2];
  return s;
}

// The defaults a user gets, with the scene's blur range on both sides of the focal plane (so the
// sign of the blur is part of the answer) and the thesis noise.
PairDfdSettings default_settings() {
  PairDfdSettings s;
  s.sigma1 = s.sigma2 = kSigma;
  s.value_min = -14;
  s.value_max = 14;
  return s;
}

}  // namespace

// A plane on either side of the focal plane (blur about +10 and −10 px): the blur and its sign come
// back with registration on, and the estimated shift is the pair's (none). ±1 px on 90 % of the
// pixels: without any shift the same settings give 0.99 (the window sees one depth, and the
// hypotheses are 1 px apart with a fine pass at 0.5).
TEST(PairRegistration, DefaultPathKeepsTheDisparityOfAPlaneOnEitherSideOfFocus) {
  for (const double depth_m : {0.9, 1.8}) {
    const Pair p = plane_pair(depth_m, 11);
    const double b = cv::mean(p.truth)[0];
    ASSERT_GT(std::abs(b), 8.0) << depth_m;
    const PairDfdResult r = pair_dfd(p.a, p.b, p.ta, p.tb, same_focus_blur_map(), default_settings());
    const BlurScore sc = score(r.value, p.truth, 16);
    EXPECT_GT(sc.within_1px, 0.9) << "depth " << depth_m << " m, blur " << b << ": "
                                  << r.report["registration"].dump();
    EXPECT_LT(std::abs(sc.median_error), 0.5) << depth_m;
    // the pair is not misregistered: a quarter pixel is the search's last step
    EXPECT_LE(std::abs(r.affine.at<float>(0, 2)), 0.25) << depth_m;
    EXPECT_LE(std::abs(r.affine.at<float>(1, 2)), 0.25) << depth_m;
  }
}

// Image B moved by a sub-pixel and by a few-pixel shift (a real rig's aperture swap moves it by
// about 5 px): the shift comes back within ¼ px (the search's last step) and the blur with it.
TEST(PairRegistration, MisregisteredPairRecoversTheShiftAndTheBlur) {
  const Pair p = plane_pair(1.8, 12);
  for (const cv::Point2d t : {cv::Point2d(0.5, 0.5), cv::Point2d(1.0, -1.0), cv::Point2d(-4.75, 3.25)}) {
    const cv::Mat moved = moved_by(p.b, t);
    const PairDfdResult r = pair_dfd(p.a, moved, p.ta, p.tb, same_focus_blur_map(), default_settings());
    EXPECT_NEAR(r.affine.at<float>(0, 2), t.x, 0.25) << t << " " << r.report["registration"].dump();
    EXPECT_NEAR(r.affine.at<float>(1, 2), t.y, 0.25) << t;
    const BlurScore sc = score(r.value, p.truth, 24);
    EXPECT_GT(sc.within_1px, 0.9) << t;
    EXPECT_LT(std::abs(sc.median_error), 0.5) << t;
  }
}

// The sub-pixel step from the quadratic through the 3×3 integer costs (4 W maps per chosen
// hypothesis instead of 16). It applies where the integer winner is the centre of the full-size
// 3×3 window; where the coarse level left the winner at the window's edge the ½ and ¼ px steps
// run instead. Over five shifts every one comes back within ¼ px, and the quadratic path is
// taken on at least two (measured: three, (¼, ¼), (−2¼, 1¾) and (3½, 2¼) px).
TEST(PairRegistration, TheSubPixelShiftComesFromTheQuadraticThroughTheIntegerCosts) {
  const Pair p = plane_pair(1.8, 12);
  int quadratic = 0;
  for (const cv::Point2d t : {cv::Point2d(0.25, 0.25), cv::Point2d(1.0, -1.0), cv::Point2d(1.25, 0.5),
                              cv::Point2d(-2.25, 1.75), cv::Point2d(3.5, 2.25)}) {
    const PairDfdResult r =
        pair_dfd(p.a, moved_by(p.b, t), p.ta, p.tb, same_focus_blur_map(), default_settings());
    const nlohmann::json& reg = r.report["registration"];
    EXPECT_NEAR(r.affine.at<float>(0, 2), t.x, 0.25) << reg.dump();
    EXPECT_NEAR(r.affine.at<float>(1, 2), t.y, 0.25) << reg.dump();
    quadratic += reg.value("subpixel", "") == "quadratic" ? 1 : 0;
  }
  EXPECT_GE(quadratic, 2);
}

// A flat image has nothing to register: the shift stays zero (ties go to the smaller shift).
TEST(PairRegistration, FlatPairIsNotShifted) {
  const cv::Mat flat(96, 96, CV_32FC1, cv::Scalar(0.5));
  const Pair p = plane_pair(1.8, 13);
  const PairShift s = estimate_pair_shift(flat, flat, p.ta, p.tb, same_focus_blur_map(), default_settings());
  EXPECT_EQ(s.shift, cv::Point2d(0, 0));
  PairDfdSettings bad = default_settings();
  bad.shift_range_px = -1;
  try {
    estimate_pair_shift(flat, flat, p.ta, p.tb, same_focus_blur_map(), bad);
    ADD_FAILURE() << "a negative shift range was accepted";
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.register_range_px");
  }
}

// A low-contrast pair (the plane's texture at a tenth of its contrast, the same noise) that needs
// no shift: its cost curve over t is nearly flat, and the search must not wander. The answer is
// never worse than no shift at all, and a shift is kept only when it passes the BIC test against
// none; on these pairs, which are not misregistered, no shift is kept.
TEST(PairRegistration, WeakPairNeedsNoShiftAndKeepsNone) {
  for (const int seed : {21, 22, 23}) {
    Pair p = plane_pair(1.8, seed);
    for (cv::Mat* m : {&p.a, &p.b}) {
      const double mean = cv::mean(*m)[0];
      *m = (*m - mean) * 0.1 + mean;
      cv::Mat noise(m->size(), CV_32F);
      cv::RNG rng(static_cast<std::uint64_t>(seed) + (m == &p.a ? 100u : 200u));
      rng.fill(noise, cv::RNG::NORMAL, 0.0, kSigma);
      *m += noise;
    }
    const PairShift s = estimate_pair_shift(p.a, p.b, p.ta, p.tb, same_focus_blur_map(), default_settings());
    EXPECT_EQ(s.shift, cv::Point2d(0, 0))
        << "seed " << seed << ": cost " << s.cost << " at zero " << s.cost_at_zero << ", log gain "
        << s.log_gain << " of " << s.min_log_gain;
    if (s.rejected) {
      EXPECT_LE(s.log_gain, s.min_log_gain);
    }
  }
}

// A misregistered pair keeps its shift, and the report says why (the BIC test passed).
TEST(PairRegistration, KeptShiftReportsItsBicDecision) {
  const Pair p = plane_pair(1.8, 24);
  const PairDfdResult r =
      pair_dfd(p.a, moved_by(p.b, {1.0, -1.0}), p.ta, p.tb, same_focus_blur_map(), default_settings());
  const auto& d = r.report["registration"]["decision"];
  EXPECT_TRUE(d["kept"].get<bool>()) << d.dump();
  EXPECT_GT(d["log_gain"].get<double>(), d["min_log_gain"].get<double>());
  EXPECT_GT(d["samples"].get<double>(), 10.0);
}
