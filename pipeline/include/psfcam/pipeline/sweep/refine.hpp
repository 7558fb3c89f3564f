#pragma once
// Stage 5: sub-frame index, depth in metres and a confidence map.

#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/sweep/index_map.hpp"
#include "psfcam/pipeline/sweep/segment_fill.hpp"

namespace psfcam::pipeline::sweep {

// Vertex of the parabola through (−1, before), (0, best), (+1, after), clamped to ±0.5 (0 at the
// ends of the stack or where the three costs are not convex).
float parabola_offset(float before, float best, float after);

// Sub-frame index (CV_32F) from one scale's costs.
cv::Mat refine_subframe(const ScaleIndexMap& scale);

// Object distance for a (fractional) frame index: linear in 1/z between the two frames around it
// (focus steps of a sweep are even in 1/z, eq 6.11–6.12). `focus_distance_m` may hold +inf.
double depth_at_index(double index, const std::vector<double>& focus_distance_m);
// Per pixel; NaN index → NaN depth; +inf where the index is at a frame focused at infinity.
cv::Mat index_to_depth(const cv::Mat& index, const std::vector<double>& focus_distance_m);

// Confidence 0..1: how distinct the cost minimum is (minimum_contrast: against the least cost more
// than 2 frames away, or the mean cost in short stacks), scaled by how the index was obtained (consistent
// across scales ×1, plane fill ×0.5, nearest fill ×0.25), so textureless regions and filled holes say they
// are guesses. With `evidence` (AllInFocusResult::evidence) it is scaled by that too: where sensor noise
// explains the weights, the in-focus image and so every frame's match with it are noise.
cv::Mat confidence_map(const ScaleIndexMap& full, const cv::Mat& fill_kind,
                       const cv::Mat& evidence = cv::Mat());

// The confidence run_sweep starts from, before scale_confidence_by_index_spread: per fill kind the
// share of its pixels within ±1 frame of the truth on the independent suite (eval/, median over
// its sweep scenes: 0.98 reliable, 0.96 plane fill, 0.71 nearest fill), rounded; times the
// evidence (AllInFocusResult::evidence) where it is below `min_evidence`, where sensor noise
// explains the in-focus weights and the index is a guess. The cost's contrast (confidence_map)
// does not separate right from wrong indices on real texture (pixels below the reliability
// contrast are right on 0.63–0.98 of them), so it is not used. `fill_kind`: CV_8U FillKind;
// `evidence` empty or CV_32F of its size; throws PipelineError("fill_kind" / "evidence").
constexpr float kConfidenceReliable = 1.0f, kConfidencePlane = 0.95f, kConfidenceNearest = 0.7f;
cv::Mat fill_confidence(const cv::Mat& fill_kind, const cv::Mat& evidence = cv::Mat(),
                        double min_evidence = 0.5);

}  // namespace psfcam::pipeline::sweep
