#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <fstream>
#include <limits>
#include <opencv2/imgcodecs.hpp>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/streaming.hpp"
#include "synthetic_stack.hpp"

namespace psfcam::pipeline::sweep {
namespace {
using namespace testing;
namespace fs = std::filesystem;

const cv::Size kSize(160, 128);
constexpr int kFrames = 20;
// The default parameters, named: GCC 12 at -O3 (the arm64 Release build) reports a
// maybe-uninitialized std::string in a SweepParams{} temporary passed by reference (a false positive).
const SweepParams kDefaults{};

// Cards: a background at index 15 with two cards (indices 4 and 9) whose edges are depth edges.
cv::Mat cards_index() {
  cv::Mat idx(kSize, CV_32F, cv::Scalar(15.0f));
  idx(cv::Rect(20, 20, 60, 70)).setTo(4.0f);
  idx(cv::Rect(95, 40, 50, 70)).setTo(9.0f);
  return idx;
}

struct Accuracy {
  double within1 = 0.0;
};

Accuracy evaluate(const SweepResult& r, const SyntheticStack& s) {
  // Skip a border of r+d px where the windows see the reflected border.
  return {fraction_within(r.index, s.true_index, 1.0, {}, 6)};
}

TEST(SweepPipeline, StaircaseStrongTextureMeetsIndexAndSharpnessTargets) {
  const auto s = render_stack(one_over_f_texture(kSize, 101), staircase_index(kSize, 5, 2.0f, 17.0f), kFrames,
                              0.7, 0.002, 1);
  const SweepResult r = run_sweep(s.frames, {}, kDefaults);
  const double ok = evaluate(r, s).within1;
  const double psnr = psnr_db(r.all_in_focus, s.sharp, 6);
  const SweepResult blend = run_sweep(s.frames, {}, parse_sweep_params({{"aif_compose", "blend"}}));
  const double psnr_blend = psnr_db(blend.all_in_focus, s.sharp, 6);
  std::printf("staircase: within ±1 %.4f, all-in-focus PSNR %.2f dB (eq 6.13's blend %.2f dB)\n", ok, psnr,
              psnr_blend);
  EXPECT_GE(ok, 0.95);  // issue target for textured pixels (all pixels are textured here)
  // This stack's in-focus frame is exactly sharp (Gaussian defocus 0.7 px per frame away from
  // focus), so the frame the index names reproduces the texture up to its noise; eq 6.13 also
  // blends the neighbouring frames. The 38 dB is met here by the composite.
  EXPECT_GE(psnr, 38.0);
  EXPECT_GT(psnr, psnr_blend);
  EXPECT_TRUE(r.depth.empty());  // no focus distances given
  // stabilise, all_in_focus, index_maps, oversegment, fill, fill_refine, edge_refine, edge_local,
  // index_median, edge_local_wide, compose, confidence, calibrate_confidence
  EXPECT_EQ(r.report["stages"].size(), 13u);
  EXPECT_EQ(blend.report["stages"].size(), 12u);  // no compose stage
}

const nlohmann::json& decision(const SweepResult& r, const std::string& name) {
  for (const auto& d : r.report["model_order"])
    if (d["decision"] == name) return d;
  ADD_FAILURE() << "no model_order decision " << name;
  static const nlohmann::json none;
  return none;
}

// The model the scene needs: a textured plane has one depth, so the index has no holes and no
// depth edges, and the fill (with its over-segmentation and refinement) and the edge passes are
// skipped, giving the same index as running them; a staircase has both and runs them. Each
// decision names its criterion and what was measured.
TEST(SweepPipeline, AFlatSceneSkipsTheFillAndTheEdgePassesAndTheStaircaseRunsThem) {
  const auto plane = render_stack(one_over_f_texture(kSize, 7), cv::Mat(kSize, CV_32F, cv::Scalar(9.0f)),
                                  kFrames, 0.7, 0.002, 1);
  const SweepResult simple = run_sweep(plane.frames, {}, kDefaults);
  EXPECT_EQ(decision(simple, "fill")["chosen"], false);
  EXPECT_EQ(decision(simple, "fill")["measured"]["hole_fraction"], 0.0);
  EXPECT_EQ(decision(simple, "fill_refine")["chosen"], false);
  for (const char* pass : {"edge_refine", "edge_local", "edge_local_wide"})
    EXPECT_EQ(decision(simple, pass)["chosen"], false) << pass;
  EXPECT_EQ(decision(simple, "motion_model")["chosen"], "identity");
  for (const auto& d : simple.report["model_order"]) {
    EXPECT_FALSE(d["criterion"].get<std::string>().empty()) << d.dump();
    EXPECT_TRUE(d.contains("measured")) << d.dump();
  }
  EXPECT_GE(fraction_within(simple.index, plane.true_index, 1.0, {}, 6), 0.99);

  const auto stairs = render_stack(one_over_f_texture(kSize, 101), staircase_index(kSize, 5, 2.0f, 17.0f),
                                   kFrames, 0.7, 0.002, 1);
  const SweepResult complex = run_sweep(stairs.frames, {}, kDefaults);
  EXPECT_EQ(decision(complex, "fill")["chosen"], true);
  EXPECT_GT(decision(complex, "fill")["measured"]["hole_fraction"].get<double>(), 0.0);
  EXPECT_EQ(decision(complex, "edge_refine")["chosen"], true);
  std::vector<std::string> ran;
  for (const auto& st : complex.report["stages"])
    if (st["model"].value("ran", true)) ran.push_back(st["name"]);
  EXPECT_NE(std::find(ran.begin(), ran.end(), "oversegment"), ran.end());
}

// The noise prefilter and the coarse tier are chosen from the stack: a clean textured stack
// gets neither; sensor noise near the texture's contrast turns the prefilter on (the measured
// noise-to-texture ratio above its threshold), and a flat noisy half, where no frame's fine
// weight stands above the noise, takes the coarse tier there.
TEST(SweepPipeline, ThePrefilterAndTheCoarseTierFollowTheStacksNoise) {
  const cv::Mat index(kSize, CV_32F, cv::Scalar(9.0f));
  const auto clean = render_stack(one_over_f_texture(kSize, 11), index, kFrames, 0.7, 0.0005, 2);
  const SweepResult c = run_sweep(clean.frames, {}, kDefaults);
  const auto& pre_clean = decision(c, "noise_prefilter");
  EXPECT_EQ(pre_clean["chosen"], false) << pre_clean.dump();
  EXPECT_LT(pre_clean["measured"]["noise_to_texture"].get<double>(),
            pre_clean["measured"]["threshold"].get<double>());
  EXPECT_EQ(decision(c, "coarse_tier")["chosen"], false);

  cv::Mat half = one_over_f_texture(kSize, 11);
  half.colRange(kSize.width / 2, kSize.width).setTo(0.5);
  const auto noisy = render_stack(half, index, kFrames, 0.7, 0.02, 3);
  const SweepResult n = run_sweep(noisy.frames, {}, kDefaults);
  const auto& pre_noisy = decision(n, "noise_prefilter");
  EXPECT_EQ(pre_noisy["chosen"], true) << pre_noisy.dump();
  EXPECT_GT(pre_noisy["measured"]["noise_to_texture"].get<double>(),
            pre_noisy["measured"]["threshold"].get<double>());
  const auto& coarse = decision(n, "coarse_tier");
  EXPECT_EQ(coarse["chosen"], true) << coarse.dump();
  EXPECT_GT(coarse["measured"]["coarse_fraction"].get<double>(), 0.2);  // most of the flat half
}

// The stages on frames reduced 2× (work_scale, the fast preset): the index and confidence come back
// at full size, the image is composed from the full-size frames, and on a staircase of 64 px steps
// the index stays within ±1 frame on 85 % of the pixels (measured 88 %: the reduced windows span
// two steps beside each step edge; on 32 px steps fast keeps only 74 %, where balanced keeps all;
// a map returned at the reduced size, shifted by the enlargement, or without its steps fails here).
TEST(SweepPipeline, ReducedWorkScaleKeepsTheFullSizeAndTheStaircase) {
  const cv::Size size(2 * kSize.width, 2 * kSize.height);
  const auto s = render_stack(one_over_f_texture(size, 101), staircase_index(size, 5, 2.0f, 17.0f), kFrames,
                              0.7, 0.002, 1);
  for (const auto& preset : {"fast", "balanced", "best"}) {
    const SweepResult r = run_sweep(s.frames, {}, parse_sweep_params({{"preset", preset}}));
    ASSERT_EQ(r.index.size(), size) << preset;
    ASSERT_EQ(r.confidence.size(), size) << preset;
    ASSERT_EQ(r.all_in_focus.size(), size) << preset;
    const double ok = evaluate(r, s).within1;
    const double psnr = psnr_db(r.all_in_focus, s.sharp, 6);
    std::printf("staircase, preset %s: within ±1 %.4f, PSNR %.2f dB, %.0f ms\n", preset, ok, psnr,
                r.report["total_ms"].get<double>());
    EXPECT_GE(ok, std::string(preset) == "fast" ? 0.85 : 0.95) << preset;
    EXPECT_GE(psnr, std::string(preset) == "fast" ? 33.0 : 38.0) << preset;
    std::vector<std::string> names;
    for (const auto& st : r.report["stages"]) names.push_back(st["name"]);
    const bool reduced = std::find(names.begin(), names.end(), "reduce") != names.end();
    EXPECT_EQ(reduced, std::string(preset) == "fast") << preset;
    EXPECT_EQ(reduced, std::find(names.begin(), names.end(), "restore") != names.end()) << preset;
    EXPECT_EQ(r.report["parameters"]["preset"], preset);
  }
  EXPECT_THROW(parse_sweep_params({{"work_scale", 3}}), PipelineError);
  EXPECT_THROW(parse_sweep_params({{"work_scale", 8}}), PipelineError);
}

TEST(ComposeAtIndex, TakesTheNearestFrameAndTheFallbackWhereTheIndexIsUnknown) {
  std::vector<cv::Mat> frames;
  for (int i = 0; i < 4; ++i) frames.emplace_back(2, 3, CV_32F, cv::Scalar(10.0f * i));
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const cv::Mat index = (cv::Mat_<float>(2, 3) << 0.4f, 0.6f, 2.49f, nan, -3.0f, 7.0f);
  const cv::Mat fallback(2, 3, CV_32F, cv::Scalar(-1.0f));
  const cv::Mat out = compose_at_index(frames, index, fallback);
  const cv::Mat expected = (cv::Mat_<float>(2, 3) << 0.0f, 10.0f, 20.0f, -1.0f, 0.0f, 30.0f);
  EXPECT_EQ(cv::norm(out, expected, cv::NORM_INF), 0.0);  // out-of-range indices clamp to the stack
  EXPECT_THROW(compose_at_index({}, index, fallback), PipelineError);
  EXPECT_THROW(compose_at_index(frames, index, cv::Mat(1, 1, CV_32F)), PipelineError);
  EXPECT_THROW(parse_sweep_params({{"aif_compose", "median"}}), PipelineError);
}

// Where the frames around the index hold the pixel's focus weights, the nearest frame; where the
// weights lie on a frame far from the index (a wrong index across texture), or noise explains them,
// or the index is unknown, eq 6.13's image (the fallback).
TEST(ComposeNearIndex, TakesTheIndexFrameOnlyWhereThePixelsWeightsAgree) {
  const cv::Size size(32, 32);
  std::vector<cv::Mat> frames{one_over_f_texture(size, 7)};
  for (int i = 1; i < 5; ++i) frames.emplace_back(size, CV_32F, cv::Scalar(0.5f));  // flat: no weight
  cv::Mat index(size, CV_32F, cv::Scalar(0.0f));
  index.colRange(0, 16).setTo(3.0f);  // frames 2–4 around it hold no weight: the index is wrong there
  index.at<float>(20, 20) = std::numeric_limits<float>::quiet_NaN();
  cv::Mat evidence(size, CV_32F, cv::Scalar(1.0f));
  evidence.rowRange(28, 32).setTo(0.2f);  // noise explains the weights
  const cv::Mat fallback(size, CV_32F, cv::Scalar(-1.0f));
  ComposeParams p;
  const cv::Mat out = compose_near_index(frames, index, fallback, evidence, p);
  EXPECT_EQ(out.at<float>(10, 5), -1.0f);                         // wrong index: fallback
  EXPECT_EQ(out.at<float>(10, 25), frames[0].at<float>(10, 25));  // index frame
  EXPECT_EQ(out.at<float>(20, 20), -1.0f);                        // unknown index
  EXPECT_EQ(out.at<float>(30, 25), -1.0f);                        // noise-explained weights
  // With no share required the index decides wherever noise does not explain the weights.
  p.min_share = 0.0;
  const cv::Mat any = compose_near_index(frames, index, fallback, evidence, p);
  EXPECT_EQ(any.at<float>(10, 5), 0.5f);
  p.reach = -1.0;
  EXPECT_THROW(compose_near_index(frames, index, fallback, evidence, p), PipelineError);
  EXPECT_THROW(parse_sweep_params({{"aif_compose_share", -0.1}}), PipelineError);
}

TEST(SweepPipeline, CardsWithOcclusionEdgesBeatDogBaseline) {
  const auto s = render_stack(one_over_f_texture(kSize, 102), cards_index(), kFrames, 0.7, 0.002, 2);
  const SweepResult zhou = run_sweep(s.frames, {}, kDefaults);
  SweepParams dog_params;
  dog_params.method = "dog";
  const SweepResult dog = run_sweep(s.frames, {}, dog_params);
  const double ok = evaluate(zhou, s).within1, ok_dog = evaluate(dog, s).within1;
  std::printf("cards: within ±1 zhou %.4f, dog %.4f\n", ok, ok_dog);
  EXPECT_GE(ok, 0.95);
  // On strongly textured cards both methods are near their limit (the misses are the few-pixel
  // bands along the card edges). Squared all-in-focus weights (AllInFocusParams::power = 2) cost
  // 0.01 at these edges (0.980 → 0.971 against DoG's 0.983); keeping level-0 indices beside
  // reliable ones (edge_keep) won back 0.007 (0.978), and the depth-edge refinement with the
  // index median 0.008 (0.986).
  EXPECT_GT(ok, ok_dog);
}

TEST(SweepPipeline, WeakTextureRegionGetsFilledAndLowConfidence) {
  // The right half is a flat grey wall (textureless) at the same depth as the textured left half.
  cv::Mat tex = one_over_f_texture(kSize, 103);
  tex.colRange(80, kSize.width).setTo(0.5);
  const auto s = render_stack(tex, cv::Mat(kSize, CV_32F, cv::Scalar(8.0f)), kFrames, 0.7, 0.002, 3);
  SweepParams dog_params;
  dog_params.method = "dog";
  const SweepResult r = run_sweep(s.frames, {}, kDefaults);
  const SweepResult dog = run_sweep(s.frames, {}, dog_params);
  SweepParams raw_params;
  raw_params.calibrate_confidence = false;
  const SweepResult raw = run_sweep(s.frames, {}, raw_params);
  const double ok = evaluate(r, s).within1, ok_dog = evaluate(dog, s).within1;
  const cv::Rect textured(10, 10, 60, 108), flat(90, 10, 60, 108);
  const double conf_textured = cv::mean(raw.confidence(textured))[0],
               conf_flat = cv::mean(raw.confidence(flat))[0];
  const double cal_textured = cv::mean(r.confidence(textured))[0], cal_flat = cv::mean(r.confidence(flat))[0];
  std::printf(
      "weak texture: within ±1 %.4f (dog %.4f), raw confidence textured %.3f flat %.3f, calibrated %.3f "
      "%.3f\n",
      ok, ok_dog, conf_textured, conf_flat, cal_textured, cal_flat);
  // No holes left (OpenCV's comparisons are false for NaN: index == index counts the known pixels).
  EXPECT_EQ(cv::countNonZero(r.index == r.index), static_cast<int>(r.index.total()));
  EXPECT_GE(ok, 0.90);  // issue target for all pixels
  EXPECT_GT(ok, ok_dog);
  EXPECT_LT(conf_flat, 0.5 * conf_textured);
  // The default (calibrated) map keeps the order: the filled wall is less certain. (Fills across
  // weak texture in a textured scene are right about 8 times in 10 on the simulator, so the
  // calibrated value stays high.)
  EXPECT_LT(cal_flat, cal_textured);
}

TEST(SweepPipeline, DepthFollowsFocusDistances) {
  const auto s = render_stack(one_over_f_texture(kSize, 104), staircase_index(kSize, 2, 5.0f, 12.0f), kFrames,
                              0.7, 0.002, 4);
  std::vector<double> z;
  for (int i = 0; i < kFrames; ++i) z.push_back(1.0 / (2.5 - 0.125 * i));  // even in dioptres: 0.4 m … 6.4 m
  const SweepResult r = run_sweep(s.frames, z, kDefaults);
  ASSERT_FALSE(r.depth.empty());
  // Band at index 5 → 1/(2.5 − 0.625) m; within ±1 frame → ±0.125 D.
  const float d = r.depth.at<float>(64, 40);
  EXPECT_NEAR(1.0 / d, 2.5 - 0.125 * 5, 0.125);
}

TEST(SweepParams, UnknownKeyAndBadValuesNameTheKey) {
  try {
    parse_sweep_params({{"dd", 3}});
    FAIL();
  } catch (const PipelineError& e) {
    EXPECT_EQ(e.field(), "params.dd");
  }
  EXPECT_THROW(parse_sweep_params({{"d", 6}}), PipelineError);
  EXPECT_THROW(parse_sweep_params({{"method", "graphcut"}}), PipelineError);
  EXPECT_THROW(parse_sweep_params({{"stabilise", "rigid"}}), PipelineError);
  EXPECT_THROW(parse_sweep_params({{"tau", "abc"}}), PipelineError);
  // The parameters added for the simulator scenes: wrong types and ranges name the key.
  // clang-format off
  for (const auto& [key, bad] : std::vector<std::pair<std::string, nlohmann::json>>{
           {"aif_prefilter", "sometimes"}, {"aif_prefilter", 3}, {"prefilter_noise_ratio", -0.1},
           {"hp_prefilter", "maybe"}, {"edge_keep", 1}, {"track_focus_fraction", 1.5},
           {"similarity", "ssd"}, {"similarity", 1}, {"coarse_d", 4}, {"coarse_d", 1}, {"scale_snr", 0},
           {"min_evidence", 1.5}, {"min_evidence", "high"}, {"fill_refine", -1}, {"fill_refine_z", -0.5},
           {"edge_refine", -2}, {"edge_refine", 2.5}, {"edge_refine_sigma", 0}, {"edge_refine_range", 0},
           {"edge_local", -1}, {"edge_local", 1.5}, {"edge_local_z", -1}, {"edge_local_context", 0},
           {"edge_local_wide", -1}, {"edge_local_wide_context", 0},
           {"index_median", 4}, {"index_median", 0}, {"confidence_spread", 0}, {"confidence_window", 4},
           {"cost_guided", -1}, {"cost_guided_eps", 0}, {"aif_compose_reach", -1}, {"aif_compose_share", 1.5},
           {"min_motion_px", 1}}) {
    // clang-format on
    try {
      parse_sweep_params({{key, bad}});
      ADD_FAILURE() << key << " = " << bad.dump() << " was accepted";
    } catch (const PipelineError& e) {
      EXPECT_EQ(e.field(), "params." + key) << bad.dump();
    }
  }
  const SweepParams q = parse_sweep_params({{"edge_keep", "false"},
                                            {"hp_prefilter", true},
                                            {"aif_prefilter", false},
                                            {"cost_guided", "0"},
                                            {"coarse_d", 0},
                                            {"similarity", "absdiff"}});
  EXPECT_FALSE(q.edge_keep);
  EXPECT_EQ(q.coarse_d, 0);  // 0 turns the coarse tier off
  EXPECT_EQ(q.similarity, "absdiff");
  EXPECT_TRUE(q.hp_prefilter);
  EXPECT_EQ(q.aif_prefilter, "off");
  EXPECT_EQ(q.cost_guided, 0);  // 0 turns the guided cost filter off
  const SweepParams p =
      parse_sweep_params({{"d", "9"}, {"tau", "1.5"}, {"method", "dog"}, {"stabilise", "off"}});
  EXPECT_EQ(p.d, 9);
  EXPECT_DOUBLE_EQ(p.tau, 1.5);
  EXPECT_EQ(p.method, "dog");
  EXPECT_EQ(p.stabilise.mode, "off");
}

TEST(SweepPipeline, RefinementsTurnOffAndTheirStagesSaySo) {
  const auto s = render_stack(one_over_f_texture(kSize, 104), staircase_index(kSize, 4, 3.0f, 16.0f), kFrames,
                              0.7, 0.002, 5);
  const SweepResult r = run_sweep(
      s.frames, {}, parse_sweep_params({{"fill_refine", 0}, {"edge_refine", 0}, {"index_median", 1}}));
  int off = 0;
  for (const auto& st : r.report["stages"])
    if (st["model"].value("off", false)) ++off;
  // fill_refine, edge_refine, edge_local and edge_local_wide (edge_refine = 0 turns all three off),
  // index_median
  EXPECT_EQ(off, 5);
  const SweepResult on = run_sweep(s.frames, {}, kDefaults);
  // The refinements only move the index at edges and holes: both runs agree on most pixels, and
  // the default run is at least as accurate.
  EXPECT_GT(fraction_within(on.index, r.index, 0.0, {}, 6), 0.8);
  EXPECT_GE(fraction_within(on.index, s.true_index, 1.0, {}, 6),
            fraction_within(r.index, s.true_index, 1.0, {}, 6));
}

TEST(SweepPipeline, FillMarginComesFromTheStackWhenTheStreamedImageMeasuredNoNoise) {
  // A live image made without the coarse tier reports σ = −1; the fill's noise margin must then
  // come from the stack itself, not fall to 0 (which let noise move textureless patches).
  const auto s = render_stack(one_over_f_texture(kSize, 106), staircase_index(kSize, 3, 4.0f, 14.0f), kFrames,
                              0.7, 0.01, 8);
  SweepParams p = parse_sweep_params({{"coarse_d", 0}, {"stabilise", "off"}});
  AllInFocusParams ap{p.d, p.eps, p.aif_power, false, 0, p.scale_snr, -1.0};
  StreamedAllInFocus live;
  live.image = all_in_focus(s.frames, ap).image;
  live.params = ap;
  live.frames = kFrames;
  live.noise_sigma = -1.0;
  p.aif_prefilter = "off";
  const SweepResult r = run_sweep(s.frames, {}, p, {}, nullptr, &live);
  bool streamed_used = false;
  double margin = -1.0, local_deviation = -1.0;
  for (const auto& st : r.report["stages"]) {
    if (st["name"] == "all_in_focus") streamed_used = st["model"].contains("source");
    if (st["name"] == "fill_refine") margin = st["model"].value("measure_margin", -1.0);
    if (st["name"] == "edge_local") local_deviation = st["model"].value("measure_deviation", -1.0);
  }
  EXPECT_TRUE(streamed_used);
  EXPECT_GT(margin, 0.0);
  EXPECT_GT(local_deviation, 0.0);  // the local edge pass's margin has the same source
}

// An image formed on demand (the daemon's live path): formed only when the frames stay as they
// were, and its sums discarded, never formed, when stabilisation warps them.
TEST(SweepPipeline, AStreamedImageFormedOnDemandIsFormedOnlyForUnwarpedFrames) {
  const auto s = render_stack(one_over_f_texture(kSize, 107), staircase_index(kSize, 3, 4.0f, 14.0f), kFrames,
                              0.7, 0.01, 8);
  const AllInFocusParams live_params = live_all_in_focus_params();
  auto run = [&](const std::string& stabilise, int& formed, int& discarded) {
    formed = discarded = 0;
    StreamedAllInFocus live;
    live.params = live_params;
    live.frames = kFrames;
    live.form = [&](StreamedAllInFocus& out, const std::vector<cv::Mat>& frames) {
      ++formed;
      const AllInFocusResult a = all_in_focus(frames, live_params);
      out.image = a.image;
      out.evidence = a.evidence;
      out.finished = true;
      out.noise_sigma = a.report.metrics.value("noise_sigma", -1.0);
    };
    live.discard = [&] { ++discarded; };
    return run_sweep(s.frames, {}, parse_sweep_params({{"stabilise", stabilise}, {"aif_prefilter", "on"}}),
                     {}, nullptr, &live);
  };
  auto aif_model = [](const SweepResult& r) {
    for (const auto& st : r.report["stages"])
      if (st["name"] == "all_in_focus") return st["model"];
    return nlohmann::json();
  };
  int formed = 0, discarded = 0;
  const SweepResult still = run("off", formed, discarded);
  EXPECT_EQ(formed, 1);
  EXPECT_EQ(discarded, 0);
  EXPECT_TRUE(aif_model(still).contains("source")) << aif_model(still).dump();
  const SweepResult moved = run("translation", formed, discarded);
  EXPECT_EQ(formed, 0);
  EXPECT_GE(discarded, 1);
  EXPECT_EQ(aif_model(moved).value("streamed_not_used", ""), "stabilisation warped the frames");
}

TEST(SweepPipeline, DogMedianAboveFiveUsesItsOwnWindow) {
  // dog_median 7 and up once ran a 5×5 median whatever was asked.
  const auto s = render_stack(one_over_f_texture(kSize, 105), staircase_index(kSize, 4, 3.0f, 16.0f), kFrames,
                              0.7, 0.01, 6);
  auto dog = [&](int median) {
    return run_sweep(s.frames, {}, parse_sweep_params({{"method", "dog"}, {"dog_median", median}}));
  };
  const SweepResult five = dog(5), nine = dog(9);
  EXPECT_LT(fraction_within(nine.index, five.index, 0.25, {}, 6), 1.0);
  EXPECT_GE(fraction_within(nine.index, s.true_index, 1.0, {}, 6),
            fraction_within(five.index, s.true_index, 1.0, {}, 6) - 0.01);
}

TEST(SweepSession, WritesResultsAndReport) {
  const fs::path dir = fs::temp_directory_path() / "psfcam_sweep_session_test";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const auto s = render_stack(one_over_f_texture({96, 80}, 105), staircase_index({96, 80}, 2, 3.0f, 8.0f), 12,
                              0.8, 0.002, 5);
  std::vector<cv::Mat> pages;
  nlohmann::json meta = {
      {"format", "psfcam-session/1"}, {"mode", "sweep"}, {"frames", nlohmann::json::array()}};
  for (int i = 0; i < 12; ++i) {
    cv::Mat q;
    s.frames[static_cast<std::size_t>(i)].convertTo(q, CV_16U, 4095.0);
    pages.push_back(q);
    meta["frames"].push_back({{"index", i}, {"focus_distance_m", 1.0 / (2.0 - 0.15 * i)}});
  }
  meta["rig"] = {{"sensor", {{"bit_depth", 12}}}};
  imageio::write_tiff(dir / "frames.tif", pages);
  std::ofstream(dir / "meta.json") << meta.dump();

  RunContext ctx;
  ctx.session_dir = dir;
  ctx.out_dir = dir / "out";
  ctx.params = {{"k", "4"}};
  double last = -1.0;
  ctx.progress = [&](double f, const std::string&) {
    EXPECT_GE(f, last);
    last = f;
  };
  const nlohmann::json report = run_session("sweep", ctx);
  EXPECT_DOUBLE_EQ(last, 1.0);
  ctx.progress = {};
  for (const char* f : {"allfocus.tif", "index.tif", "depth.tif", "confidence.tif", "allfocus.png",
                        "index.png", "depth.png", "confidence.png", "report.json"})
    EXPECT_TRUE(fs::exists(ctx.out_dir / f)) << f;
  EXPECT_EQ(report["parameters"]["k"], 4);
  EXPECT_EQ(report["input"]["bit_depth"], 12);
  const auto index = imageio::read_tiff(ctx.out_dir / "index.tif");
  ASSERT_EQ(index.size(), 1u);
  EXPECT_EQ(index[0].type(), CV_32F);

  std::atomic<bool> cancel{true};
  ctx.cancel = &cancel;
  EXPECT_THROW(run_session("sweep", ctx), PipelineError);
  ctx.cancel = nullptr;
  ctx.params = {{"bogus", 1}};
  EXPECT_THROW(run_session("sweep", ctx), PipelineError);
  fs::remove_all(dir);
}

// What a camera without psfcam gives: a folder of 8-bit colour JPEGs named in focus order and no
// meta.json. The in-focus image, the index map and the confidence come back (no depth: no focus
// distances), in grey, and report.json says the input was colour.
TEST(SweepSession, FolderOfColourJpegsWithoutMetadata) {
  const fs::path dir = fs::temp_directory_path() / "psfcam_sweep_jpeg_test";
  fs::remove_all(dir);
  fs::create_directories(dir / "in");
  const cv::Size size(128, 96);
  constexpr int n = 12;
  const auto s =
      render_stack(one_over_f_texture(size, 106), staircase_index(size, 3, 2.0f, 9.0f), n, 0.8, 0.002, 6);
  for (int i = 0; i < n; ++i) {
    cv::Mat grey8, bgr;
    s.frames[static_cast<std::size_t>(i)].convertTo(grey8, CV_8U, 255.0);
    cv::Mat channels[] = {grey8 * 0.9, grey8, grey8 * 0.8};  // a tinted colour image
    cv::merge(channels, 3, bgr);
    char name[32];
    std::snprintf(name, sizeof name, "IMG_%04d.jpg", 100 + i);
    ASSERT_TRUE(cv::imwrite((dir / "in" / name).string(), bgr, {cv::IMWRITE_JPEG_QUALITY, 92}));
  }
  RunContext ctx;
  ctx.session_dir = dir / "in";
  ctx.out_dir = dir / "out";
  const nlohmann::json report = run_session("sweep", ctx);
  for (const char* f : {"allfocus.tif", "index.tif", "confidence.tif", "allfocus.png", "index.png",
                        "confidence.png", "report.json"})
    EXPECT_TRUE(fs::exists(ctx.out_dir / f)) << f;
  EXPECT_FALSE(fs::exists(ctx.out_dir / "depth.tif"));
  EXPECT_TRUE(report["input"]["colour"].get<bool>());
  EXPECT_EQ(report["frames"], n);
  const auto index = imageio::read_tiff(ctx.out_dir / "index.tif");
  ASSERT_EQ(index.size(), 1u);
  const double ok = fraction_within(index[0], s.true_index, 1.0, {}, 6);
  std::printf("colour JPEG folder: within ±1 %.4f\n", ok);
  // Measured 0.981. The bound is the all-pixel target: 8-bit quantisation and JPEG block
  // artefacts are noise the pipeline must live with, not a reason for a lower bar.
  EXPECT_GE(ok, 0.9);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
