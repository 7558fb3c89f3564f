#pragma once
// Blur-size search machinery shared by the two-image depth methods (depth from diffusion, coded-pair
// DFD): for each sampled hypothesis k a per-pixel energy E_k(x, y) (a residual aggregated over a
// local window) is fed in order; the search keeps, per pixel, the minimum, the energies either side
// of it and the mean, so it never holds all hypotheses in memory (5 float maps per image, whatever
// the number of hypotheses). From them it gives the arg-min refined to a fraction of a sample and a
// confidence from the shape of the energy curve.
//
// Numerical kernels only: no I/O, no threads of its own.

#include <opencv2/core.hpp>
#include <vector>

namespace psfcam::pipeline {

// Local aggregation of a residual: mean over a (2·radius+1)² box (O(1) per pixel, edges reflected).
void aggregate_local(const cv::Mat& residual, cv::Mat& energy, int radius_px);

class HypothesisSearch {
 public:
  // size: the energy maps' size; hypothesis_count ≥ 1.
  HypothesisSearch(cv::Size size, int hypothesis_count);

  // Energy of the next hypothesis (k = 0, 1, … in order), CV_32FC1 of `size`. NaN pixels never win.
  void add(const cv::Mat& energy);
  int added() const { return added_; }
  int hypothesis_count() const { return count_; }

  // Integer arg-min per pixel (CV_32SC1; −1 where every energy was NaN).
  const cv::Mat& best_index() const { return best_k_; }
  // Minimum energy per pixel (CV_32FC1).
  const cv::Mat& min_energy() const { return best_e_; }
  // Mean energy over the hypotheses per pixel (CV_32FC1).
  cv::Mat mean_energy() const;

  // Sub-sample arg-min (CV_32FC1, in hypothesis index units): the vertex of the parabola through
  // E at k−1, k, k+1 (offset clamped to ±0.5); at the first / last hypothesis the index itself.
  // NaN where best_index is −1.
  cv::Mat refined_index() const;

  // Confidence in [0, 1] (CV_32FC1): (E_mean − E_min) / (E_mean + noise_floor). Near 1 where one
  // hypothesis explains the data far better than the average one; near 0 for a flat curve
  // (textureless patch) or when even the best residual is at the noise floor of a blank patch.
  // noise_floor: the energy pure noise leaves (same units as the energies), ≥ 0.
  cv::Mat confidence(double noise_floor) const;

  // True where the arg-min is the first or last hypothesis (the truth may lie outside the range).
  cv::Mat at_range_end() const;

 private:
  int count_;
  int added_ = 0;
  cv::Mat best_e_;    // E at the arg-min
  cv::Mat before_e_;  // E at arg-min − 1 (NaN if none)
  cv::Mat after_e_;   // E at arg-min + 1 (NaN until seen)
  cv::Mat best_k_;    // arg-min index
  cv::Mat sum_e_;     // Σ_k E_k over finite values
  cv::Mat prev_e_;    // E_{k−1}
};

// Fractional hypothesis index → hypothesis value by linear interpolation between neighbouring
// samples (values must be increasing). NaN stays NaN.
cv::Mat index_to_value(const cv::Mat& fractional_index, const std::vector<double>& values);

// Evenly spaced samples: count values from first to last inclusive (count ≥ 2), or {first} for 1.
std::vector<double> linear_samples(double first, double last, int count);

}  // namespace psfcam::pipeline
