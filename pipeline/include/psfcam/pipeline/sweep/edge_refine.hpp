#pragma once
// Depth-edge refinement of the in-focus index. Eq 6.16 compares (2r+1)² windows, so within r px of
// a depth edge the window holds both sides and the nearer side's index spreads over the farther
// one (2–4 px on the simulator's staircase and cards). Where the index spans more than
// `min_range` frames within the window, each pixel chooses among the indices found r px away in
// the four directions (and its own) the one whose frame is sharpest at the pixel itself, by the
// DoG focus measure over a small Gaussian window (dog_focus_measure). Only those few candidates
// are compared, so the narrow measure's noise cannot pick an arbitrary frame; elsewhere the index
// is left as it is.

#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/sweep/stage_report.hpp"

namespace psfcam::pipeline::sweep {

struct EdgeRefineParams {
  int radius = 5;          // candidates ±radius px away; the zone's window is (2·radius+1)²; 0 = off
  double sigma = 2.0;      // Gaussian window (px) over |DoG| of the candidates' frames
  double min_range = 2.0;  // frames: the index's max − min over the window that marks a depth edge
  // refine_local_edges: passes (0 = off) with the narrow and the wide quadrants, the narrow ones'
  // margin in noise deviations, and the context ratio above which the own index is taken to come
  // from a stronger structure elsewhere in the window.
  int local_passes = 3;
  int wide_passes = 3;
  double local_z = 3.0;
  double local_context = 2.5;
  // The wide pass's ratio: its measure is lower beside any edge, so the same ratio would call own
  // indices borrowed along textured steps (simulator strong staircase: 27 more wrong pixels at
  // 2.5, 0.003 of them at 2, none at 4).
  double wide_context = 4.0;
};

struct EdgeRefineResult {
  cv::Mat index;  // CV_32F: the input with edge pixels set to their chosen candidate's index
  StageReport report;
};

// `frames`: the registered stack (CV_32F, same size); `index`: CV_32F 0-based sub-frame index, NaN
// unknown (NaN pixels and NaN candidates are skipped). Throws PipelineError("params.edge_refine*")
// for bad parameters.
EdgeRefineResult refine_depth_edges(const std::vector<cv::Mat>& frames, const cv::Mat& index,
                                    const EdgeRefineParams& params);

// The same choice by the pixel's own texture, after refine_depth_edges. Its Gaussian-window measure
// still sees a strong edge up to about 8 px away: beside a bright textured object in front of a
// weakly textured background, the object's index keeps a ring of 5–10 px of background (the
// simulator's halo scene). Here each candidate frame's measure is the least of the four 3×3 means
// of |Laplacian| centred diagonally next to the pixel: an edge 2 px away or further misses at least
// one of them. It is noisier, so a candidate replaces the own index only by more than `local_z`
// standard deviations of the difference of two noise measures (sensor noise of std `noise_sigma`;
// no margin for noise_sigma ≤ 0), except where the own frame's mean |Laplacian| over the window is
// more than `local_context` × (its measure at the pixel + one deviation): there a stronger
// structure elsewhere in the window chose the own index, and the pixel's own measure decides. Up to
// `local_passes` passes, each on the zone of the index the previous one left, stopping when one
// changes nothing.
//
// `wide`: the same with the four 5×5 means centred 2 px diagonally away (an edge up to 4 px away
// misses one), up to `wide_passes` passes, and only where the own index was borrowed by the ratio
// `wide_context` (there with no margin): near a step between two textured surfaces every candidate
// frame has a blurred quadrant at that reach, so elsewhere it would judge by blur, not by the
// pixel. run_sweep runs it after the index median, the narrow one before. Throws
// PipelineError("params.edge_local*", "params.edge_refine*") for bad parameters.
EdgeRefineResult refine_local_edges(const std::vector<cv::Mat>& frames, const cv::Mat& index,
                                    const EdgeRefineParams& params, double noise_sigma, bool wide = false);

// The fill's counterpart: a hole the fill gave its nearest reliable index may lie across a depth
// edge from it (weak texture leaves few reliable indices, and the nearest can be on the
// neighbouring surface). Each filled pixel (NaN in `reliable`, a number in `filled`) takes, of its
// fill value and the nearest reliable index to its left, right, above and below, the one whose
// frame has the largest |DoG| measure over a Gaussian window `sigma` (wider than the edges' σ: these
// pixels have little texture). Another candidate replaces the fill value only where its measure
// exceeds the fill value's by more than `min_z` standard deviations of the difference of two noise
// measures (sensor noise of std `noise_sigma`, dog_noise_measure_std; no such check for
// noise_sigma ≤ 0): on a textureless patch every frame's measure is noise. sigma = 0 is off.
// Throws PipelineError("params.fill_refine") for sigma < 0.
EdgeRefineResult refine_filled(const std::vector<cv::Mat>& frames, const cv::Mat& filled,
                               const cv::Mat& reliable, double sigma, double noise_sigma = -1.0,
                               double min_z = 3.0);

// The standard deviation of dog_focus_measure (window `sigma`) over white noise of std
// `noise_sigma`.
double dog_noise_measure_std(double noise_sigma, double sigma);

// ksize×ksize median of the index (odd ksize; 1 = unchanged): a window's odd pixels out, straight
// depth edges kept. Runs on the index quantised to 256 levels over its range (cv::medianBlur takes
// 8-bit only above 5 px), so the median is exact to (max − min)/255 frames; a pixel within that of
// its median keeps its own value. NaN stays NaN and counts as the lowest index in its neighbours'
// windows. Throws PipelineError("params.index_median") for an even or negative ksize.
EdgeRefineResult median_index(const cv::Mat& index, int ksize);

// Multiplies `confidence` (CV_32F, in place) by exp(−(s/spread)²), s the standard deviation of the
// index over the ksize×ksize window (NaN left out). Near a depth edge or where the index is unstable
// the window holds several depths and no single frame there is sure; on a surface s is the index's
// own noise (0.3–0.5 frame on the simulator). Throws PipelineError("params.confidence_spread") for
// spread ≤ 0. The index's case of scale_confidence_by_spread (confidence_spread.hpp).
void scale_confidence_by_index_spread(cv::Mat& confidence, const cv::Mat& index, int ksize, double spread);

}  // namespace psfcam::pipeline::sweep
