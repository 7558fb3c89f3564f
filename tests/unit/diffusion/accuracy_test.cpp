// Accuracy of depth from diffusion on the simulator's renderings of the thesis's two experiments
// (§5.5.2 playing cards, §5.5.3 relief). The simulator renders with its own layered forward model
// (sub-pixel PSFs, occlusion, Poisson–Gaussian noise, 12-bit quantisation, diffuser transmittance
// 0.9), so these figures are not an inverse crime.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>
#include <vector>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"
#include "synthetic_pair.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

struct PairRun {
  sim::SimulatedSession session;
  DiffusionPairResult result;
};

PairRun run_sim(const std::string& scene, const nlohmann::json& rig, const nlohmann::json& sim_params,
                const nlohmann::json& params) {
  PairRun run;
  run.session = sim::simulate(scene, "diffusion_pair", rig, sim_params);
  const auto& s = run.session;
  const int bits = rig["optics"].value("bit_depth", 12);
  const cv::Mat clear = to_unit_float(s.frames.at(0), bits);
  const cv::Mat diffused = to_unit_float(s.frames.at(1), bits);
  const double focus_mm = s.meta["frames"][0]["focus_distance_m"].get<double>() * 1e3;
  const DiffusionPairConfig config = config_from_rig(rig, params, clear.size(), focus_mm);
  run.result = run_diffusion_pair(clear, diffused, config);
  return run;
}

// Median estimated depth per distinct true depth (the cards are constant-depth layers), over
// pixels at least `erode_px` from another card so the window never straddles an edge.
std::map<float, double> median_per_level(const cv::Mat& truth, const cv::Mat& estimate, int erode_px) {
  std::vector<float> levels;
  for (int y = 0; y < truth.rows; ++y)
    for (int x = 0; x < truth.cols; ++x) {
      const float t = truth.at<float>(y, x);
      if (std::find(levels.begin(), levels.end(), t) == levels.end()) levels.push_back(t);
    }
  std::map<float, double> out;
  for (float level : levels) {
    cv::Mat mask = truth == level;
    cv::erode(mask, mask,
              cv::getStructuringElement(cv::MORPH_RECT, cv::Size(2 * erode_px + 1, 2 * erode_px + 1)));
    std::vector<float> v;
    for (int y = 0; y < truth.rows; ++y)
      for (int x = 0; x < truth.cols; ++x)
        if (mask.at<uchar>(y, x) && std::isfinite(estimate.at<float>(y, x)))
          v.push_back(estimate.at<float>(y, x));
    if (v.size() < 50) continue;
    std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
    out[level] = v[v.size() / 2];
  }
  return out;
}

nlohmann::json cards_rig() {
  nlohmann::json rig = sim::load_rig("sim-lcos");
  rig["optics"]["f_number"] = 1.8;  // thesis: Canon EF 50 mm f/1.8
  rig["diffuser"] = {{"profile", "gaussian"}, {"angle_deg", 20.0}, {"distance_mm", 500.0}};
  return rig;
}

const nlohmann::json kCardsSim = {{"width", 256}, {"height", 192}, {"seed", 4}};
const nlohmann::json kCardsParams = {
    {"depth_min_mm", 0.5}, {"depth_max_mm", 3.0}, {"hypotheses", 30}, {"window_radius_px", 8}};

// Five cards 0.29 mm apart, the top one 1 mm behind a 20° Gaussian diffuser at 500 mm: the thesis
// reports 0.1 mm precision (fig. 5.7). Each card's median depth must be within 0.1 mm and the five
// must come out in order.
TEST(DiffusionAccuracy, FiveStackedCardsWithinATenthOfAMillimetre) {
  const PairRun run = run_sim("cards", cards_rig(), kCardsSim, kCardsParams);
  const auto medians = median_per_level(run.session.depth.at(0), run.result.depth_mm, 10);
  ASSERT_EQ(medians.size(), 5u);
  double previous = -1.0;
  for (const auto& [truth, median] : medians) {
    EXPECT_NEAR(median, truth, 0.1) << "card at " << truth << " mm";
    EXPECT_GT(median, previous) << "cards out of order at " << truth << " mm";
    previous = median;
  }
  // the diffuser's transmittance (0.9 in the simulator) comes back as the reflection gain
  EXPECT_NEAR(run.result.reflection.a, 0.9, 0.03);
  EXPECT_NEAR(run.result.reflection.b, 0.0, 0.02);
}

// Prop. 5.2.2: P2 = P1 ⊗ D whatever the lens PSF. The same cards with the lens focused 11 mm in front
// of them (a ≈ 9 px defocus disk at f/1.8, beyond the 6 mm depth of field) give the same depths.
TEST(DiffusionAccuracy, DepthDoesNotDependOnLensDefocus) {
  nlohmann::json defocused = kCardsSim;
  defocused["focus_m"] = 0.490;
  const PairRun sharp = run_sim("cards", cards_rig(), kCardsSim, kCardsParams);
  const PairRun blurred = run_sim("cards", cards_rig(), defocused, kCardsParams);
  const auto m_sharp = median_per_level(sharp.session.depth.at(0), sharp.result.depth_mm, 10);
  const auto m_blurred = median_per_level(blurred.session.depth.at(0), blurred.result.depth_mm, 10);
  ASSERT_EQ(m_sharp.size(), 5u);
  ASSERT_EQ(m_blurred.size(), 5u);
  for (const auto& [truth, median] : m_blurred) {
    EXPECT_NEAR(median, truth, 0.1) << "defocused, card at " << truth;
    EXPECT_NEAR(median, m_sharp.at(truth), 0.1) << "card at " << truth;
  }
}

// An asymmetric (coma-like) lens PSF with a synthetic pair: the estimated size must not move.
TEST(DiffusionAccuracy, AsymmetricLensPsfLeavesTheSizeUnchanged) {
  const cv::Mat texture = test::random_texture(cv::Size(128, 128), 41);
  cv::Mat coma(9, 9, CV_32FC1, cv::Scalar(0));
  for (int i = 0; i < 5; ++i) coma.at<float>(4 + i / 2, 4 + i) = 1.0f / (1.0f + i);  // a fanned streak
  coma.at<float>(2, 3) = 0.4f;
  coma /= cv::sum(coma)[0];
  DiffusionSearchParams p;
  p.sizes_px = {0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0};
  p.window_radius_px = 6;
  p.fft_threads = 1;
  std::vector<double> medians;
  for (const cv::Mat& lens : {cv::Mat(1, 1, CV_32FC1, cv::Scalar(1.0f)), coma}) {
    cv::Mat clear = test::convolve(texture, lens);
    cv::Mat diffused = test::convolve(clear, test::shared_diffusion_kernel(false, 2.8));
    test::add_noise(clear, 0.003, 1);
    test::add_noise(diffused, 0.003, 2);
    const cv::Mat s = estimate_diffusion_sizes(clear, diffused, p).size_px(cv::Rect(16, 16, 96, 96)).clone();
    std::vector<float> v(s.begin<float>(), s.end<float>());
    std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
    medians.push_back(v[v.size() / 2]);
  }
  EXPECT_NEAR(medians[0], 2.8, 0.1);
  EXPECT_NEAR(medians[1], 2.8, 0.1);  // same tolerance: the lens PSF must not matter
}

// Depth RMSE (mm) and unknown-pixel count of depth from diffusion on the simulated relief, away
// from a border as wide as the largest kernel plus the window (no content comes from beyond the frame
// edge in the diffused image).
struct ReliefScore {
  double rmse_mm = 0.0;
  int scored = 0;
  int unknown = 0;
  double median_confidence = 0.0;
};

ReliefScore relief_score(const nlohmann::json& rig, bool calibrate_confidence = true) {
  const PairRun run = run_sim("relief", rig, {{"width", 320}, {"height", 256}, {"seed", 5}},
                              {{"depth_min_mm", 0.5},
                               {"depth_max_mm", 5.5},
                               {"hypotheses", 30},
                               {"calibrate_confidence", calibrate_confidence}});
  const cv::Mat& truth = run.session.depth.at(0);
  const cv::Mat& est = run.result.depth_mm;
  const int border = 32;
  double sum2 = 0.0;
  ReliefScore score;
  std::vector<float> confidence;
  for (int y = border; y < truth.rows - border; ++y)
    for (int x = border; x < truth.cols - border; ++x) {
      if (std::isfinite(run.result.confidence.at<float>(y, x)))
        confidence.push_back(run.result.confidence.at<float>(y, x));
      const float e = est.at<float>(y, x);
      if (!std::isfinite(e)) {
        ++score.unknown;
        continue;
      }
      sum2 += (e - truth.at<float>(y, x)) * (e - truth.at<float>(y, x));
      ++score.scored;
    }
  if (score.scored > 0) score.rmse_mm = std::sqrt(sum2 / score.scored);
  if (confidence.empty()) return score;
  const auto mid = confidence.begin() + static_cast<std::ptrdiff_t>(confidence.size() / 2);
  std::nth_element(confidence.begin(), mid, confidence.end());
  score.median_confidence = *mid;
  return score;
}

// Thesis §5.5.3: a 4 mm relief at 300 mm, 28.8 mm f/4.5 compact camera, a 5° Gaussian diffuser →
// 0.25 mm. The rig rates the diffuser as its vendor does, by FWHM (θ_std = 2.12°): the kernel's
// standard deviation then runs 1.7–8.4 px over the relief, 1.7 px per mm.
TEST(DiffusionAccuracy, FourMillimetreReliefRmseWithinAQuarterMillimetre) {
  const ReliefScore score = relief_score(sim::load_rig("sim-g5-diffusion"));
  ASSERT_GT(score.scored, 0);
  RecordProperty("rmse_mm", std::to_string(score.rmse_mm));  // 0.17 mm when written
  EXPECT_LE(score.rmse_mm, 0.25);
  EXPECT_LT(score.unknown, score.scored / 20);  // the textured relief is almost everywhere estimable
}

// The same relief through a 5° pillbox (half-angle; radius 4–20 px): the sharp edge of the pillbox
// keeps the diffusion signal at high frequencies, so even these large kernels resolve the relief.
TEST(DiffusionAccuracy, FourMillimetreReliefThroughAPillboxDiffuser) {
  nlohmann::json rig = sim::load_rig("sim-g5-diffusion");
  rig["diffuser"] = {{"profile", "pillbox"}, {"angle_deg", 5.0}, {"distance_mm", 300.0}};
  const ReliefScore score = relief_score(rig);
  ASSERT_GT(score.scored, 0);
  RecordProperty("rmse_mm", std::to_string(score.rmse_mm));  // 0.19 mm when written
  EXPECT_LE(score.rmse_mm, 0.25);
  EXPECT_LT(score.unknown, score.scored / 20);
}

// A rig that does not say its diffuser's profile: the pair is searched with both, and the one whose
// best sizes leave the lower residual is kept. The relief through the 5° pillbox and the cards
// through the 20° Gaussian each come out with their own profile, and as accurate as when the rig
// says it (the tests above: 0.25 mm RMSE, each card within 0.1 mm).
TEST(DiffusionAccuracy, AnUnsaidProfileIsChosenFromThePair) {
  nlohmann::json pill = sim::load_rig("sim-g5-diffusion");
  pill["diffuser"] = {{"profile", "pillbox"}, {"angle_deg", 5.0}, {"distance_mm", 300.0}};
  const sim::SimulatedSession relief =
      sim::simulate("relief", "diffusion_pair", pill, {{"width", 320}, {"height", 256}, {"seed", 5}});
  nlohmann::json unsaid = pill;
  unsaid["diffuser"].erase("profile");
  const int bits = pill["optics"].value("bit_depth", 12);
  const double focus_mm = relief.meta["frames"][0]["focus_distance_m"].get<double>() * 1e3;
  const cv::Mat clear = to_unit_float(relief.frames.at(0), bits),
                diffused = to_unit_float(relief.frames.at(1), bits);
  const DiffusionPairConfig config = config_from_rig(
      unsaid, {{"depth_min_mm", 0.5}, {"depth_max_mm", 5.5}, {"hypotheses", 30}}, clear.size(), focus_mm);
  ASSERT_TRUE(config.choose_profile);
  const DiffusionPairResult r = run_diffusion_pair(clear, diffused, config);
  EXPECT_EQ(r.report["diffuser"]["profile"], "pillbox");
  const nlohmann::json& choice = r.report["diffuser"]["profile_choice"];
  EXPECT_LT(choice["pillbox_mean_residual"].get<double>(), choice["gaussian_mean_residual"].get<double>());
  const cv::Mat& truth = relief.depth.at(0);
  double sum2 = 0.0;
  int scored = 0;
  for (int y = 32; y < truth.rows - 32; ++y)
    for (int x = 32; x < truth.cols - 32; ++x)
      if (const float e = r.depth_mm.at<float>(y, x); std::isfinite(e)) {
        sum2 += (e - truth.at<float>(y, x)) * (e - truth.at<float>(y, x));
        ++scored;
      }
  ASSERT_GT(scored, 0);
  EXPECT_LE(std::sqrt(sum2 / scored), 0.25);

  nlohmann::json cards = cards_rig();
  cards["diffuser"].erase("profile");
  const PairRun gauss = [&] {
    PairRun run;
    run.session = sim::simulate("cards", "diffusion_pair", cards_rig(), kCardsSim);
    const cv::Mat c1 = to_unit_float(run.session.frames.at(0), bits),
                  c2 = to_unit_float(run.session.frames.at(1), bits);
    const double f_mm = run.session.meta["frames"][0]["focus_distance_m"].get<double>() * 1e3;
    run.result = run_diffusion_pair(c1, c2, config_from_rig(cards, kCardsParams, c1.size(), f_mm));
    return run;
  }();
  EXPECT_EQ(gauss.result.report["diffuser"]["profile"], "gaussian");
  const auto medians = median_per_level(gauss.session.depth.at(0), gauss.result.depth_mm, 10);
  ASSERT_EQ(medians.size(), 5u);
  for (const auto& [level, median] : medians) EXPECT_NEAR(median, level, 0.1) << "card at " << level << " mm";
  // model_order names the choice with both figures
  bool named = false;
  for (const auto& d : gauss.result.report["model_order"])
    if (d.value("decision", "") == "profile") named = d["measured"].contains("gaussian_mean_residual");
  EXPECT_TRUE(named);
}

// Where it breaks: a Gaussian whose standard deviation (not FWHM) is 5° spreads 4–20 px over the
// relief. A 20 px Gaussian passes nothing above 1/(2π·20) ≈ 0.008 cycles/px, periods longer than
// the 25 px aggregation window, so neighbouring sizes differ by less than the noise inside one
// window; the relief comes out at 0.7–0.8 mm RMSE. The test pins the failure so that a change
// that fixes it (or makes it worse) is seen, and checks the estimator says it is unsure.
TEST(DiffusionAccuracy, WideGaussianDiffuserOnTheReliefIsCoarseAndSaysSo) {
  nlohmann::json rig = sim::load_rig("sim-g5-diffusion");
  rig["diffuser"] = {{"profile", "gaussian"}, {"angle_deg", 5.0}, {"distance_mm", 300.0}};
  const ReliefScore wide = relief_score(rig);
  const ReliefScore rated = relief_score(sim::load_rig("sim-g5-diffusion"));
  ASSERT_GT(wide.scored, 0);
  RecordProperty("rmse_mm", std::to_string(wide.rmse_mm));  // 0.77 mm when written
  EXPECT_GT(wide.rmse_mm, 2.0 * rated.rmse_mm);
  // The raw score: median 0.12 against 0.26 when written, the flatter energy curves show.
  const ReliefScore wide_raw = relief_score(rig, false);
  const ReliefScore rated_raw = relief_score(sim::load_rig("sim-g5-diffusion"), false);
  EXPECT_LT(wide_raw.median_confidence, 0.7 * rated_raw.median_confidence);
  // The default, calibrated: a pixel within ±0.05 mm is unlikely (0.16 when written).
  EXPECT_LT(wide.median_confidence, 0.5);
}

// Depth RMSE (mm) of circular-pair depth from defocus (radius ratio 1.5, focused at the nearest
// point so blur has one sign) on the relief rendered through `rig`'s lens without the diffuser.
double circular_pair_dfd_relief_rmse(const nlohmann::json& rig) {
  const auto session =
      sim::simulate("relief", "coded_pair", rig, {{"width", 320}, {"height", 256}, {"seed", 5}});
  const std::filesystem::path dir =
      std::filesystem::temp_directory_path() / ("psfcam-relief-dfd-" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  sim::write_session(session, dir);
  RunContext ctx;
  ctx.session_dir = dir;
  ctx.params = {{"blur_range", "0:4.5"}};
  const nlohmann::json report = run_session("coded_pair", ctx);
  EXPECT_TRUE(std::filesystem::exists(dir / "depth.tif")) << report.dump();
  if (!std::filesystem::exists(dir / "depth.tif")) return std::nan("");
  const cv::Mat depth_m = imageio::read_tiff(dir / "depth.tif").at(0);
  std::filesystem::remove_all(dir);
  const cv::Mat& truth = session.depth.at(0);  // mm behind the diffuser plane (300 mm)
  const int border = 32;
  double sum2 = 0.0;
  int n = 0;
  for (int y = border; y < truth.rows - border; ++y)
    for (int x = border; x < truth.cols - border; ++x) {
      const float z = depth_m.at<float>(y, x);
      if (!std::isfinite(z)) continue;
      const double e = z * 1000.0 - 300.0 - truth.at<float>(y, x);
      sum2 += e * e;
      ++n;
    }
  return n > 0 ? std::sqrt(sum2 / n) : std::nan("");
}

// A strongly aberrated lens: a 6 px coma-like flare at 30° on a 1 px Gaussian core, the same for
// every depth (the simulator convolves every frame with it, diffused or not).
nlohmann::json aberrated(nlohmann::json rig) {
  rig["optics"]["aberration"] = {{"coma_px", 6.0}, {"coma_angle_deg", 30.0}, {"blur_px", 1.0}};
  return rig;
}

// The comparison of §5.5.3: the same scene, lens and sensor, with depth from defocus by a circular
// aperture pair instead of the diffuser. The whole 4 mm relief spans under 4 px of blur at f/4.5 and
// 300 mm, so each 0.1 px of blur error is 0.1 mm of depth. On the simulator's ideal lens DFD does
// resolve the relief, with about twice the error of depth from diffusion (0.37 against 0.17 mm when
// written); the test holds that ordering with a margin of 1.5×.
TEST(DiffusionAccuracy, CircularPairDfdWithTheSameLensIsLessAccurateOnTheRelief) {
  const nlohmann::json rig = sim::load_rig("sim-g5-diffusion");
  const double rmse = circular_pair_dfd_relief_rmse(rig);
  const ReliefScore dfdiff = relief_score(rig);
  RecordProperty("dfd_rmse_mm", std::to_string(rmse));
  RecordProperty("dfdiff_rmse_mm", std::to_string(dfdiff.rmse_mm));
  std::printf("relief depth RMSE, ideal lens: circular-pair DFD %.3f mm, depth from diffusion %.3f mm\n",
              rmse, dfdiff.rmse_mm);
  EXPECT_GT(rmse, 1.5 * dfdiff.rmse_mm);
}

// Prop. 5.2.2 on a real lens: the diffused patch is the clear patch ⊗ D whatever the lens PSF, so
// depth from diffusion through the aberrated lens stays within 0.05 mm RMSE of the ideal lens
// (0.18 against 0.17 mm when written) and inside the 0.25 mm bound. DFD models the lens PSF as the
// aperture scaled by defocus, so the unmodelled flare is taken for blur: 1.20 mm RMSE when written,
// over a quarter of the 4 mm relief. This is the thesis's "DFD cannot resolve it" with a lens that
// is not ideal; the test asks DFD's error to be at least 0.8 mm and 4× depth from diffusion's.
TEST(DiffusionAccuracy, AnAberratedLensLeavesDepthFromDiffusionAloneAndDefeatsDfd) {
  const nlohmann::json rig = aberrated(sim::load_rig("sim-g5-diffusion"));
  const ReliefScore ideal = relief_score(sim::load_rig("sim-g5-diffusion"));
  const ReliefScore dfdiff = relief_score(rig);
  const double dfd = circular_pair_dfd_relief_rmse(rig);
  RecordProperty("dfdiff_rmse_mm", std::to_string(dfdiff.rmse_mm));
  RecordProperty("dfd_rmse_mm", std::to_string(dfd));
  std::printf(
      "relief depth RMSE, aberrated lens: circular-pair DFD %.3f mm, depth from diffusion %.3f mm (ideal "
      "lens %.3f)\n",
      dfd, dfdiff.rmse_mm, ideal.rmse_mm);
  EXPECT_LE(dfdiff.rmse_mm, 0.25);
  EXPECT_NEAR(dfdiff.rmse_mm, ideal.rmse_mm, 0.05);
  EXPECT_GT(dfd, 0.8);
  EXPECT_GT(dfd, 4.0 * dfdiff.rmse_mm);
}

}  // namespace
}  // namespace psfcam::pipeline::diffusion
