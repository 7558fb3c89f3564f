#pragma once
// Internal: eq 6.15's running argmin over the frames for one stripe of rows (parallel_stripes.hpp),
// shared by the index-map stage and the DoG baseline (which minimises −focus measure). Per pixel it
// keeps the best frame, its cost and its two neighbours' (for the sub-frame parabola), the sum of
// the costs (for the mean) and, when asked, the least cost more than kFar frames from the
// minimum: the costs of the frames i−2 and i−3 kept, the least cost of the frames before those,
// and the least cost since kFar frames after the running minimum.

#include <algorithm>
#include <limits>
#include <opencv2/core.hpp>

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"

namespace psfcam::pipeline::sweep::detail {

class StripeArgmin {
 public:
  static constexpr int kFar = 2;

  // `out` has its maps allocated at full size (cost_far too when `track_far`).
  StripeArgmin(ScaleIndexMap& out, const Stripe& st, int cols, bool track_far)
      : out_(out), begin_(st.begin), end_(st.end), track_far_(track_far) {
    const int rows = st.end - st.begin;
    const cv::Scalar inf(kInf);
    recent_[0] = cv::Mat(rows, cols, CV_32F, inf);
    sum_ = cv::Mat(rows, cols, CV_32F, cv::Scalar(0));
    best_frame_ = out.best_frame.rowRange(begin_, end_);
    best_ = out.cost_best.rowRange(begin_, end_);
    before_ = out.cost_before.rowRange(begin_, end_);
    after_ = out.cost_after.rowRange(begin_, end_);
    best_.setTo(inf);
    before_.setTo(inf);
    after_.setTo(inf);
    best_frame_.setTo(0);
    if (track_far_) {
      recent_[1] = cv::Mat(rows, cols, CV_32F, inf);
      recent_[2] = cv::Mat(rows, cols, CV_32F, inf);
      lagged_min_ = cv::Mat(rows, cols, CV_32F, inf);
      far_before_ = cv::Mat(rows, cols, CV_32F, inf);
      far_after_ = cv::Mat(rows, cols, CV_32F, inf);
    }
  }

  // Frame i's cost for this stripe, from row `off` of `cost` on (the stripe's read rows begin
  // `off` rows above its output rows), for i = 0, 1, 2, … in turn. `negate`: `cost` holds a
  // measure to maximise.
  void add(int i, const cv::Mat& cost, int off, bool negate = false) {
    const float sign = negate ? -1.0f : 1.0f;
    for (int y = 0; y < best_.rows; ++y) {
      const float* s = cost.ptr<float>(y + off);
      float* acc = sum_.ptr<float>(y);
      int* idx = best_frame_.ptr<int>(y);
      float* b = best_.ptr<float>(y);
      float* bb = before_.ptr<float>(y);
      float* ba = after_.ptr<float>(y);
      if (!track_far_) {
        float* p = recent_[0].ptr<float>(y);  // frame i − 1's cost, then frame i's
        for (int x = 0; x < best_.cols; ++x) {
          const float v = sign * s[x];
          if (v < b[x]) {
            bb[x] = i > 0 ? p[x] : kInf;
            b[x] = v;
            ba[x] = kInf;
            idx[x] = i;
          } else if (idx[x] == i - 1) {
            ba[x] = v;
          }
          p[x] = v;
          acc[x] += v;
        }
        continue;
      }
      // The last three frames' costs rotate through recent_: frame i − 1's is read, and frame i's
      // takes the place of frame i − 3's once that has entered the lagged minimum.
      const float* p = recent_[static_cast<std::size_t>((i + 2) % 3)].ptr<float>(y);
      float* p3 = recent_[static_cast<std::size_t>(i % 3)].ptr<float>(y);
      float* lag = lagged_min_.ptr<float>(y);
      float* fb = far_before_.ptr<float>(y);
      float* fa = far_after_.ptr<float>(y);
      for (int x = 0; x < best_.cols; ++x) {
        const float v = sign * s[x];
        lag[x] = std::min(lag[x], p3[x]);  // least cost of frames 0 … i − kFar − 1
        if (v < b[x]) {
          bb[x] = i > 0 ? p[x] : kInf;
          b[x] = v;
          ba[x] = kInf;
          idx[x] = i;
          fb[x] = lag[x];
          fa[x] = kInf;
        } else {
          if (idx[x] == i - 1) ba[x] = v;
          if (i - idx[x] > kFar) fa[x] = std::min(fa[x], v);
        }
        p3[x] = v;
        acc[x] += v;
      }
    }
  }

  // After the last frame: the mean cost over `frames`, and the far cost.
  void finish(int frames) {
    sum_.convertTo(out_.cost_mean.rowRange(begin_, end_), CV_32F, 1.0 / frames);
    if (track_far_) {
      cv::Mat far = out_.cost_far.rowRange(begin_, end_);
      cv::min(far_before_, far_after_, far);
    }
  }

 private:
  static constexpr float kInf = std::numeric_limits<float>::infinity();
  ScaleIndexMap& out_;
  int begin_, end_;
  bool track_far_;
  cv::Mat recent_[3];  // the last costs: [0] only, or three in rotation when tracking the far cost
  cv::Mat sum_, best_frame_, best_, before_, after_;
  cv::Mat lagged_min_, far_before_, far_after_;
};

}  // namespace psfcam::pipeline::sweep::detail
