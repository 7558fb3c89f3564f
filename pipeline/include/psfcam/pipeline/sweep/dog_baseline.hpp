#pragma once
// Baseline for comparison (thesis §6.6): a photomontage-style focus measure — local contrast from a
// difference of Gaussians — maximised per pixel. The thesis smoothed it with a graph cut; here the
// focus measure is aggregated by a Gaussian window and the index map median-filtered (stated in
// docs/methods.md §5), which is the cheap spatial prior such baselines are usually run with.

#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/sweep/stage_report.hpp"

namespace psfcam::pipeline::sweep {

struct DogParams {
  double sigma_fine_px = 1.0;
  double sigma_coarse_px = 2.0;
  double aggregate_sigma_px = 3.0;  // Gaussian window over |DoG|
  int median_px = 5;                // median filter of the index map (odd; 1 = none)
};

struct DogResult {
  cv::Mat index;         // CV_32F, sub-frame (parabola around the maximum), then median-filtered
  cv::Mat all_in_focus;  // each pixel from its argmax frame (photomontage)
  cv::Mat confidence;    // (best − mean)/best of the focus measure, 0..1
  StageReport report;
};

// |G_fine ⊗ F − G_coarse ⊗ F| aggregated by a Gaussian window.
cv::Mat dog_focus_measure(const cv::Mat& frame, const DogParams& params);

DogResult dog_index_map(const std::vector<cv::Mat>& frames, const DogParams& params);

}  // namespace psfcam::pipeline::sweep
