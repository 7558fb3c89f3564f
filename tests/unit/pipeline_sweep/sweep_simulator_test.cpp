// Accuracy on the rig simulator (sim/: layered occlusion-aware blur, sweep integration during the
// exposure, Poisson–Gaussian noise, 12-bit quantisation) — a stricter forward model than the one
// the pipeline inverts. Small frames keep the tests fast; figures are printed for the report.
#include <gtest/gtest.h>

#include <cmath>
#include <string>

#include "psfcam/pipeline/stack_io.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"
#include "psfcam/sim/simulate.hpp"
#include "sweep_scene_score.hpp"

namespace psfcam::pipeline::sweep {
namespace {

using sweep_score::SceneScore;
using sweep_score::score;

struct Pair {
  SceneScore zhou, dog;
  double oracle_psnr_db = 0;  // each pixel from the frame nearest its true index (unshaken scenes)
};

Pair run_scene(const std::string& scene, nlohmann::json params) {
  params["width"] = 256;
  params["height"] = 192;
  const auto s = sim::simulate(scene, "sweep", sim::load_rig("sim-voicecoil"), params);
  const int bits = s.meta["rig"]["sensor"].value("bit_depth", 12);
  std::vector<cv::Mat> frames;
  for (const auto& f : s.frames) frames.push_back(to_unit_grey(f, bits));
  const auto z = focus_distances_from_meta(s.meta, static_cast<int>(frames.size()), "meta.json");
  // The defaults but the raw confidence score: these tests judge how the score separates right
  // pixels from wrong ones. The default map of it (calibrated, strictly increasing, so it keeps the
  // order) is tested in confidence_calibration_test.cpp.
  SweepParams defaults;
  defaults.calibrate_confidence = false;
  SweepParams dog;
  dog.method = "dog";
  const SweepResult zhou = run_sweep(frames, z, defaults);
  Pair p{score(zhou, s), score(run_sweep(frames, z, dog), s)};
  SweepResult oracle = zhou;
  oracle.all_in_focus = compose_at_index(
      frames, sim::in_focus_index_in_frame(s, static_cast<int>(frames.size()) / 2), zhou.all_in_focus);
  p.oracle_psnr_db = score(oracle, s).psnr_db;
  // Built step by step: g++ 12 -O3 reports a false -Wrestrict on the one-expression concatenation.
  std::string label = scene;
  if (params.contains("texture")) label.append("/").append(params["texture"].get<std::string>());
  std::printf(
      "%-22s frames %zu  zhou: ±1 all %.3f textured %.3f PSNR %.2f dB confidence right %.3f wrong %.3f, "
      "right if ≥ 0.5 %.3f / < 0.5 %.3f | dog: ±1 all %.3f textured %.3f PSNR %.2f dB | oracle PSNR %.2f "
      "dB\n",
      label.c_str(), s.frames.size(), p.zhou.within1_all, p.zhou.within1_textured, p.zhou.psnr_db,
      p.zhou.confidence_right, p.zhou.confidence_wrong, p.zhou.right_if_confident, p.zhou.right_if_unsure,
      p.dog.within1_all, p.dog.within1_textured, p.dog.psnr_db, p.oracle_psnr_db);
  return p;
}

// The returned in-focus image (aif_compose=near) takes the frame nearest the index only where the
// pixel's own focus weights agree with it and noise does not explain them, eq 6.13's blend
// elsewhere. On the independent suite (eval/, docs/results/sweep/realdata-sweep-2026-12-18.md)
// that gains 2.7 dB median over the nearest frame everywhere (aif_compose=index), which loses
// where a fill crossed a textureless region or noise outweighs weak texture. Here, where the index
// is right on 99 % of the pixels and every frame at the index is as sharp as the stack allows, the
// blended pixels cost 0.3–0.4 dB against aif_compose=index (staircase 25.9 against 26.3 dB, cards
// 25.8 against 26.2): the PSNR checks against DoG's photomontage allow 0.3 dB for that.
constexpr double kBlendAllowanceDb = 0.3;

// Floors below are what the implementation reaches today minus about 0.05 for the simulator's
// evolution (noise draws, renderer changes); the targets (≥ 0.95 textured, ≥ 0.90 all,
// ≥ 38 dB) are reported in docs/results/sweep/ with the figures. "Better than DoG" is asserted
// where it holds; its margins are 0.006–0.018 (staircases, cards, balls), so a failure there after
// a simulator change means re-measuring, not necessarily a regression. The same holds for the
// all-in-focus PSNR against DoG's photomontage (0.2–0.3 dB on the staircase, cards and balls; on
// the shaken staircase 27.0 against 26.9 dB, not asserted): the image is composed from the final
// index (SweepParams::aif_compose), each pixel from the frame nearest it.
//
// Every step edge of this staircase is an occlusion edge with 30–100 px of blur on its far side.
// Eq 6.16's comparison with the in-focus image spreads the near step's index 2–4 px over the far
// one (the d×d weights and the (2r+1)² window both straddle the edge): 0.974 on its own, below
// DoG's 0.985, whose narrower measure misses 1–2 px. The depth-edge refinement (edge_refine: the
// candidates r px away judged by a σ = 2 px DoG measure at the pixel), its pass by the pixel's own
// |Laplacian| (edge_local) and the (2r+1)² median of the index bring it to 0.993. Confidence: 0.83
// where the index is right, 0.20 where it is wrong (the cost contrast against the deepest cost
// more than 2 frames away, times the index's spread over the window).
TEST(SweepSimulator, StaircaseStrongTexture) {
  const Pair p = run_scene("staircase", {{"texture", "strong"}});
  EXPECT_GE(p.zhou.within1_textured, 0.95);
  EXPECT_GE(p.zhou.within1_all, 0.90);
  EXPECT_GT(p.zhou.within1_all, p.dog.within1_all);              // 0.993 against 0.985
  EXPECT_GT(p.zhou.psnr_db, p.dog.psnr_db - kBlendAllowanceDb);  // 25.9 against 26.0 dB
  EXPECT_GT(p.zhou.confidence_right, 2.0 * p.zhou.confidence_wrong);
}

// Five cards spread over the depth range (the simulator's cards scene on a rig without a
// diffuser), each nearer card covering the lower right of the one behind: occlusion edges in both
// directions and corners. Measured: ±1 on 0.990 (0.940 without the index refinements, 0.975
// without the local edge pass); DoG 0.972. Confidence 0.83 right, 0.19 wrong.
TEST(SweepSimulator, CardsWithOcclusionEdges) {
  const Pair p = run_scene("cards", {});
  EXPECT_GE(p.zhou.within1_textured, 0.95);
  EXPECT_GE(p.zhou.within1_all, 0.90);
  EXPECT_GT(p.zhou.within1_all, p.dog.within1_all);              // 0.990 against 0.972
  EXPECT_GT(p.zhou.psnr_db, p.dog.psnr_db - kBlendAllowanceDb);  // 25.8 against 25.9 dB
  EXPECT_GT(p.zhou.confidence_right, 2.0 * p.zhou.confidence_wrong);
}

// The simulator's weak (wood) texture lies below the noise of the 3×3 Laplacian in every frame
// (its std there, 0.0255–0.0259, is what the noise alone gives). What carries it: eq 6.16's
// similarity as a normalised correlation (the absolute difference favoured the most defocused
// frame, the one nearest the noise-averaged in-focus image), the coarse tier of eq 6.14's weights
// on the 99.6 % of pixels where no frame's fine weight stands 8× above the noise floor, the fill of
// indices whose weights the noise explains (min_evidence), and the choice among the nearest
// reliable indices for the 60 % of pixels filled (fill_refine: the nearest one alone was right on
// 0.36 of step 6, 1.3 frames from its neighbour). Measured: ±1 on 0.925 of all pixels (0.961
// textured); DoG 0.707 (0.955 textured). fill_refine's noise margin of 2 deviations keeps
// textureless patches from being moved by noise (none: 0.932 / 0.968 here, but the bench stack's
// flat panel fell 0.989 → 0.984; 3 deviations: 0.910 / 0.951, behind DoG's textured pixels). The
// floor is 0.925 minus 0.05 as above; the textured margin over DoG is 0.006, the smallest of the
// "better than DoG" checks.
TEST(SweepSimulator, StaircaseWeakTexture) {
  const Pair p = run_scene("staircase", {{"texture", "weak"}});
  EXPECT_GT(p.zhou.within1_all, 0.875);
  EXPECT_GE(p.zhou.within1_textured, 0.95);  // the target
  EXPECT_GT(p.zhou.within1_all, p.dog.within1_all);
  EXPECT_GT(p.zhou.within1_textured, p.dog.within1_textured);  // 0.961 against 0.955
  EXPECT_GE(p.zhou.psnr_db, 38.0);  // the target, met where the texture is weak (42.6 dB)
}

// What the issue asks where the index fails: the confidence map says so. The confidence starts
// from the share of each fill kind the independent suite finds right (fill_confidence) and is
// scaled by the evidence where noise explains the weights: the wrong indices here, in weak texture
// under noise, carry 0.21 on average against 0.61 for the right ones (with the cost-contrast
// confidence, 0.02 against 0.14: lower, but on real texture that contrast marked right pixels as
// unsure as often as wrong ones). The checks: wrong indices below a quarter (a refocus client's
// "guess"), and below 0.4 of the right ones'.
TEST(SweepSimulator, WeakTextureKeepsConfidenceLowWhereIndexIsWrong) {
  const Pair p = run_scene("staircase", {{"texture", "weak"}});
  EXPECT_LT(p.zhou.confidence_wrong, 0.25);
  EXPECT_LT(p.zhou.confidence_wrong, 0.4 * p.zhou.confidence_right);
}

// The halo case: a bright textured card in front of highlights on a dark, faintly textured far
// background. Measured: ±1 on 0.981 of all pixels (0.969 textured; DoG 0.462 / 0.758). Without
// the local edge passes 0.928 / 0.906: the card's sharp edge in frame 0 kept a 5–10 px ring of
// background at the card's index; the narrow pass takes back most of it (0.959 / 0.935) and the
// wide one, after the median, the pixels 2–4 px out (its blur-spread edge). The dark background,
// textureless at the d×d scale, takes the coarse tier of the weights (70 % of pixels). Of the 482
// wrong textured pixels, 466 lie within 4 px outside the card: background whose own texture (std
// 0.004 of full scale) is below the textured threshold, counted as textured because its 7×7
// window reaches the card's edge. Mean confidence is 0.58 where the index is right and below 0.001
// where it is wrong (the index's spread over the window beside the card). The checks: the issue's
// 0.95 textured and 0.90 on all pixels, wrong indices below a quarter of the right ones'
// confidence, and eq 6.16 ahead of DoG by 0.3 (measured 0.52).
TEST(SweepSimulator, HighlightsHalo) {
  const Pair p = run_scene("highlights", {});
  EXPECT_LT(p.zhou.confidence_wrong, 0.25 * p.zhou.confidence_right);
  EXPECT_GE(p.zhou.within1_textured, 0.95);
  EXPECT_GE(p.zhou.within1_all, 0.90);
  EXPECT_GT(p.zhou.within1_all, p.dog.within1_all + 0.3);
  EXPECT_GT(p.zhou.psnr_db, p.dog.psnr_db);  // 23.1 against 20.9 dB
}

// Moving balls (fig. 6.1): the scene is sharp only near the two ends of the sweep, so 35 of its 37
// frames carry only the noise floor of eq 6.14's weight; with plain W they outweighed the sharp
// frame and the index sat ~22 frames low (±1 on 0.3 %); W² (AllInFocusParams::power) fixed it.
// The balls cross a pixel in one or two frames, mostly out of focus. The simulator's truth once
// interpolated the blur's jump between wall and ball as a focus crossing, and so scored the wall's
// in-focus frame as wrong on 5000 pixels (0.882 for both methods;
// SweepTruth.AMovingObjectsPassageIsNotTakenForAFocusCrossing). Against the corrected truth:
// ±1 on 0.985 (0.979 without the local edge pass, which tied with DoG: 866 wrong pixels against
// 868), DoG 0.979. Confidence: the balls' passage keeps a smooth, filled index, so its wrong
// pixels are not marked by the index's spread (mean 0.99 right, 0.67 wrong); of the pixels below
// 0.5, 0.69 are right, against 0.99 above. The floor is 0.985 minus 0.05, as above.
// All-in-focus: 25.8 dB composed from the index, 26.7 dB for eq 6.13's blend. The truth is the
// middle frame's page, with the balls where they were then; a composite shows each ball where it
// was in focus, a blend averages the passage away.
TEST(SweepSimulator, MovingBalls) {
  const Pair p = run_scene("balls", {});
  EXPECT_GT(p.zhou.within1_all, 0.935);
  EXPECT_GT(p.zhou.within1_all, p.dog.within1_all);  // 0.985 against 0.979
  EXPECT_GT(p.zhou.psnr_db, p.dog.psnr_db);          // 25.8 against 25.5 dB
  EXPECT_LT(p.zhou.right_if_unsure, p.zhou.right_if_confident - 0.2);
}

// A 1.5 px-per-frame random walk (24 px over the sweep), scored on the reference frame's grid.
// Measured 0.992 (0.973 without the index refinements); DoG 0.985. DoG once showed 0.57:
// stabilisation wrote each warp into the buffer of the caller's previous frame, so the DoG run,
// second on the same frames, saw scrambled ones (Stabilise.CallersFramesAreNotOverwritten).
TEST(SweepSimulator, CameraShake) {
  const Pair p = run_scene("staircase", {{"texture", "strong"}, {"shake_px", 1.5}});
  EXPECT_GE(p.zhou.within1_textured, 0.95);          // the target
  EXPECT_GE(p.dog.within1_textured, 0.95);           // the baseline sees the same registered frames
  EXPECT_GT(p.zhou.within1_all, p.dog.within1_all);  // 0.992 against 0.985
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
