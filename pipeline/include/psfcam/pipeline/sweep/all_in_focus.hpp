#pragma once
// Stage 2: the space-time in-focus image (thesis §6.5.1), a focus-weighted mean of the stack that
// needs no index map: I(x) = Σ_i W_i(x)·F_i(x) / (Σ_i W_i(x) + ε)  (eq 6.13), with W_i(x) the
// variance of the Laplacian over the d×d patch around x in frame i (eq 6.14).

#include "psfcam/pipeline/sweep/stage_report.hpp"

#include <opencv2/core.hpp>

#include <vector>

namespace psfcam::pipeline::sweep {

struct AllInFocusParams {
  int d = 7;           // patch side (odd, ≥ 3)
  double eps = 1e-10;  // ε of eq 6.13, in the units of the (powered) weights
  // The weights of eq 6.13 are W_i^power (eq 6.14's W_i for power 1). With many frames and sensor
  // noise, every defocused frame keeps a noise floor of var(∇²) and together they outweigh the one
  // sharp frame; squaring keeps the ordering and lets the sharp frame dominate (pipeline/README.md).
  int power = 2;
  // The Laplacian of eq 6.14 is taken after the pyramid's binomial smoothing (high_pass in
  // index_map.hpp): the weights then rank frames by texture, not by their sensor noise. It costs
  // resolution of small blur changes, so the sweep pipeline turns it on only for noisy stacks
  // (noise_to_texture).
  bool prefilter = false;
};

// Sensor noise σ of a frame by Immerkær's estimator (the mean |response| to the 3×3 mask
// [1 −2 1; −2 4 −2; 1 −2 1], which cancels locally planar signal), in the frame's units.
double noise_sigma(const cv::Mat& frame);

// How much of the sharpest frame's Laplacian energy is noise: 20σ²/max_i var(∇²F_i), with σ the
// smallest noise_sigma of the first, middle and last frames (the most defocused frame has the
// least texture to leak into the estimate) and 20 the 3×3 Laplacian's noise gain.
double noise_to_texture(const std::vector<cv::Mat>& frames, double* sigma = nullptr);

// W_i of eq 6.14 for one CV_32F frame: var(Laplacian) over d×d, computed with two box filters.
// `laplacian` and `scratch` are work buffers (reused between calls).
void focus_weight(const cv::Mat& frame, int d, cv::Mat& weight, cv::Mat& laplacian, cv::Mat& scratch,
                  bool prefilter = false);
cv::Mat focus_weight(const cv::Mat& frame, int d, bool prefilter = false);

// Running sums of eq 6.13. Where every weight vanishes (a flat or saturated region) the result
// falls back to the plain mean of the frames instead of dividing 0 by ε.
class AllInFocusAccumulator {
 public:
  AllInFocusAccumulator() = default;
  AllInFocusAccumulator(cv::Size size, double eps, int power = 2);
  void add(const cv::Mat& frame, const cv::Mat& weight);
  void merge(const AllInFocusAccumulator& other);  // sums of another accumulator (same size)
  cv::Mat result() const;
  int frames() const { return frames_; }
  std::size_t bytes() const { return 3 * weighted_.total() * sizeof(float); }

 private:
  cv::Mat weighted_, weights_, plain_;
  double eps_ = 1e-10;
  int power_ = 2;
  int frames_ = 0;
};

struct AllInFocusResult {
  cv::Mat image;  // CV_32F, the range of the input
  StageReport report;
};

AllInFocusResult all_in_focus(const std::vector<cv::Mat>& frames, const AllInFocusParams& params);

}  // namespace psfcam::pipeline::sweep
