#pragma once
// Stage 3: in-focus index maps at several pyramid levels and their merge by consistency (thesis
// §6.5.2–6.5.3). At one scale the index is the frame whose high frequencies are most similar to the
// all-in-focus image: M(x) = argmin_i S(F_i, I)(x) (eq 6.15), S = local aggregate of the difference
// of the high-passed patches (eq 6.16). Across k levels (2×2 reduction each) an index is kept only
// where all levels agree within τ (eq 6.17) — all levels that can resolve τ frames there: each
// level's blur change per frame halves with its pixel size, so a coarse level's cost curve can be
// too flat around its minimum to place it within ±τ frames. Such a level abstains at that pixel
// instead of vetoing (resolves_index); level 0 must always resolve.

#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/sweep/stage_report.hpp"

namespace psfcam::pipeline::sweep {

// The similarity cost at one scale, reduced to what the later stages need: the best frame and the
// costs of it and its two neighbours (for sub-frame refinement) and the mean over frames (for
// confidence). Costs of neighbours outside the stack are +inf.
struct ScaleIndexMap {
  cv::Mat best_frame;   // CV_32S, argmin_i S_i
  cv::Mat cost_best;    // CV_32F, S at the best frame
  cv::Mat cost_before;  // CV_32F, S at best − 1
  cv::Mat cost_after;   // CV_32F, S at best + 1
  cv::Mat cost_mean;    // CV_32F, mean_i S_i
  // CV_32F, the least S_i more than 2 frames from the best (+inf if none): where a window holds
  // two depths, or noise, a second minimum as deep as the first (index_map_at_scale only).
  cv::Mat cost_far;
};

// Eq 6.16's high-pass: the 3×3 Laplacian (the text lost the operator; the Laplacian matches the
// one the weights of eq 6.14 use). With `prefilter` the image is first smoothed by the 5-tap
// binomial [1 4 6 4 1]/16 (σ ≈ 1 px), the filter every pyramid reduction applies before it
// decimates: at full resolution the bare Laplacian's band is where sensor noise outweighs texture
// (its noise gain is √20), and the sharpest frame's advantage lies below that band.
void high_pass(const cv::Mat& image, cv::Mat& out, bool prefilter = false);

// How distinct the cost minimum is, CV_32F in [0, 1]: (ref − best)/ref with ref the least cost
// more than 2 frames from the minimum (cost_far) where the stack has one, the mean cost otherwise;
// 0 where ref ≤ 0. A second minimum as deep as the first (two depths in the window, or noise that
// matches itself) gives 0. Level-0 reliability (IndexMapParams::min_contrast) and the confidence
// map both use it.
cv::Mat minimum_contrast(const ScaleIndexMap& scale);

// Eq 6.16's similarity S of the high-passed frame and in-focus image over the window (the text
// lost the operator). `ncc`: 1 − normalised correlation, Σ H(F_i)H(I) / √(Σ H(F_i)² Σ H(I)²).
// `absdiff`: Σ |H(F_i) − H(I)|. Where the in-focus image averages noise, the difference is
// smallest for the frame with the least energy in the band, the most defocused; the correlation
// is largest for the frame whose texture I carries, whatever its energy.
enum class Similarity { ncc, absdiff };

// Eq 6.15–6.16 at one scale. The pillbox of radius r is a (2r+1)² box (separable; a square window
// instead of a disc changes the aggregate only at its corners).
// `guided_radius` > 0: each frame's cost slice is smoothed by the guided filter (He et al.,
// cv::ximgproc) with the in-focus image as guide, radius `guided_radius` px and regularisation
// `guided_eps` (guide intensity²) before the arg-min: an edge-aware aggregation of the focus cost
// volume, which follows the in-focus image's edges instead of spreading each cost over the box.
ScaleIndexMap index_map_at_scale(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus, int r,
                                 bool prefilter = false, Similarity similarity = Similarity::ncc,
                                 int guided_radius = 0, double guided_eps = 1e-3);

// The number of pyramid levels (≤ k) at which a (2r+1)² window still sees local structure: the
// coarsest level keeps at least 4·(2r+1) pixels along the image's shorter side, so its window
// covers at most a quarter of the image.
int supported_levels(cv::Size size, int k, int r);

// Whether one level's cost curve resolves its minimum to within ±τ frames (CV_8U, 255 = yes). The
// parabola through the costs at best−1, best, best+1 (one-sided at the ends of the stack) predicts
// the rise τ frames from the minimum, c·τ²/2 with c the curvature; the level resolves τ where that
// rise is at least `min_rise` of the cost at the minimum, S_best being the level's floor of noise
// and residual mismatch that the rise must stand out of.
cv::Mat resolves_index(const ScaleIndexMap& scale, double tau, double min_rise);

// Fraction of the pixels where both maps hold an index (not NaN) at which they agree within τ.
double level_agreement(const cv::Mat& level0, const cv::Mat& level, double tau);

// Eq 6.17: D0 = M_0 where max_l M_l − min_l M_l < τ, NaN elsewhere. Maps are CV_32F, full size. A
// NaN in a level l ≥ 1 means that level abstains at that pixel (it cannot resolve τ frames there);
// a NaN in M_0 stays NaN.
cv::Mat merge_consistent(const std::vector<cv::Mat>& level_maps, double tau);

// Beside an occlusion edge the coarser levels' windows straddle both depths, so eq 6.17 rejects
// level-0 indices that are right. Where `reliable` is NaN but `level0` has an index within τ of the
// smallest or the largest reliable index in the (2r+1)² window around the pixel (a depth present
// next to it), that index is kept. Returns the number of pixels kept; `reliable` is updated.
int keep_level0_beside_reliable(cv::Mat& reliable, const cv::Mat& level0, int r, double tau);

struct IndexMapParams {
  int r = 5;
  int k = 7;
  double tau = 1.0;
  // An index is reliable only where the level-0 cost minimum is also distinct:
  // (far − best)/far ≥ min_contrast, far the least cost more than 2 frames away (ScaleIndexMap::
  // cost_far; the mean cost in stacks of 5 frames or fewer). Where the stack has no texture every frame
  // matches the in-focus image equally and the minimum is noise (contrast ≈ 0.1–0.2 for 20 frames); with few
  // pyramid levels (small images) such noise indices can agree across levels by chance.
  double min_contrast = 0.3;
  // resolves_index threshold: a level takes part in the eq 6.17 check at a pixel only where its
  // cost rises by ≥ min_rise·S_best within ±τ frames of its minimum.
  double min_rise = 0.1;
  // A pyramid level is used only while it agrees with level 0 (within τ) on at least this fraction
  // of the pixels both resolve. Each level halves the blur change per frame in its own pixels;
  // once that change is smaller than what registration error and noise do to a frame, the level's
  // minima are mostly wrong (fig. 6.8's space-scale effect turned into noise), it would veto good
  // level-0 indices, and every coarser level is worse. This chooses the number of levels from the
  // stack itself: many for a fast sweep (large blur change per frame), few for a slow one.
  double min_level_agreement = 0.9;
  // Level 0's high-pass smooths first (high_pass); coarser levels are already smoothed by their
  // reduction. Off by default (SweepParams::hp_prefilter).
  bool prefilter = false;
  // keep_level0_beside_reliable after the merge (SweepParams::edge_keep).
  bool keep_level0_at_edges = true;
  Similarity similarity = Similarity::ncc;  // SweepParams::similarity
  // Where sensor noise explains more than half of the in-focus weights' peak (evidence < 0.5),
  // the in-focus image there is mostly one frame's noise, and that frame matches it best
  // whatever its focus: such indices go to the fill.
  double min_evidence = 0.5;
  // Level 0's cost slices through the guided filter (index_map_at_scale; 0 = off).
  int guided_radius = 0;
  double guided_eps = 1e-3;
};

struct MultiScaleIndex {
  ScaleIndexMap full;               // level 0 costs
  cv::Mat full_index;               // CV_32F sub-frame index at level 0
  std::vector<cv::Mat> level_maps;  // CV_32F sub-frame index per level used, upsampled to full
                                    // size; NaN where the level abstains (level 0: where it does
                                    // not resolve τ frames or its contrast is below min_contrast)
  cv::Mat reliable;                 // D0, CV_32F, NaN = not consistent
  int levels_used = 0;
  StageReport report;
};

// `evidence` (AllInFocusResult::evidence, may be empty): level 0 is unreliable where it is below
// params.min_evidence. `level1`: the frames each through cv::pyrDown, if the caller has them
// (StabiliseResult::reduced), used instead of reducing the frames again and freed with that level;
// ignored unless there is one per frame, each of pyrDown's size and type.
MultiScaleIndex multiscale_index_maps(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus,
                                      const IndexMapParams& params, const cv::Mat& evidence = cv::Mat(),
                                      std::vector<cv::Mat> level1 = {});

}  // namespace psfcam::pipeline::sweep
