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
#include <opencv2/core/hal/intrin.hpp>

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
    for (int y = 0; y < best_.rows; ++y) add_row(i, y, cost.ptr<float>(y + off), negate);
  }

  // add(i, cost_i, off) and then add(i + 1, cost_next, off), the same operations in the same order
  // per pixel, with the state planes read and written once for both frames (the running state is
  // about ten planes: at full size the pass is bound by their traffic, not by its compares).
  void add_two(int i, const cv::Mat& cost_i, const cv::Mat& cost_next, int off) {
    if (!track_far_) {
      add(i, cost_i, off);
      add(i + 1, cost_next, off);
      return;
    }
    for (int y = 0; y < best_.rows; ++y) {
      Row r = far_row(i, y, cost_i.ptr<float>(y + off));
      add_two_tracking_far(i, r, cost_next.ptr<float>(y + off),
                           recent_[static_cast<std::size_t>((i + 1) % 3)].ptr<float>(y), best_.cols);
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
  // add() for the stripe's output row y: s[x] is frame i's cost at column x.
  void add_row(int i, int y, const float* s, bool negate) {
    const float sign = negate ? -1.0f : 1.0f;
    if (!track_far_) {
      float* acc = sum_.ptr<float>(y);
      int* idx = best_frame_.ptr<int>(y);
      float* b = best_.ptr<float>(y);
      float* bb = before_.ptr<float>(y);
      float* ba = after_.ptr<float>(y);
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
      return;
    }
    add_tracking_far(i, sign, far_row(i, y, s), best_.cols);
  }

  struct Row {
    const float* s;
    float* acc;
    int* idx;
    float *b, *bb, *ba;
    const float* p;  // frame i − 1's cost
    float *p3, *lag, *fb, *fa;
  };

  // Row y's state for frame i. The last three frames' costs rotate through recent_: frame i − 1's
  // is read, and frame i's takes the place of frame i − 3's once that has entered the lagged minimum.
  Row far_row(int i, int y, const float* s) {
    return Row{s,
               sum_.ptr<float>(y),
               best_frame_.ptr<int>(y),
               best_.ptr<float>(y),
               before_.ptr<float>(y),
               after_.ptr<float>(y),
               recent_[static_cast<std::size_t>((i + 2) % 3)].ptr<float>(y),
               recent_[static_cast<std::size_t>(i % 3)].ptr<float>(y),
               lagged_min_.ptr<float>(y),
               far_before_.ptr<float>(y),
               far_after_.ptr<float>(y)};
  }

#if CV_SIMD128
  // One pixel group's running state with the far cost, in registers.
  struct Lanes {
    cv::v_float32x4 acc, b, bb, ba, lag, fb, fa;
    cv::v_int32x4 idx;
    void load(const Row& r, int x) {
      acc = cv::v_load(r.acc + x);
      b = cv::v_load(r.b + x);
      bb = cv::v_load(r.bb + x);
      ba = cv::v_load(r.ba + x);
      lag = cv::v_load(r.lag + x);
      fb = cv::v_load(r.fb + x);
      fa = cv::v_load(r.fa + x);
      idx = cv::v_load(r.idx + x);
    }
    void store(const Row& r, int x) const {
      cv::v_store(r.acc + x, acc);
      cv::v_store(r.b + x, b);
      cv::v_store(r.bb + x, bb);
      cv::v_store(r.ba + x, ba);
      cv::v_store(r.lag + x, lag);
      cv::v_store(r.fb + x, fb);
      cv::v_store(r.fa + x, fa);
      cv::v_store(r.idx + x, idx);
    }
    // Frame i's cost v, with p frame i − 1's cost and p3 frame i − 3's (compare-and-select: the
    // values of the scalar step below).
    void step(int i, const cv::v_float32x4& v, const cv::v_float32x4& p, const cv::v_float32x4& p3) {
      const cv::v_float32x4 inf = cv::v_setall_f32(kInf);
      lag = cv::v_select(p3 < lag, p3, lag);  // std::min(lag, p3)
      const cv::v_float32x4 better = v < b;
      const cv::v_float32x4 was_prev = cv::v_reinterpret_as_f32(idx == cv::v_setall_s32(i - 1));
      const cv::v_float32x4 beyond = cv::v_reinterpret_as_f32(cv::v_setall_s32(i - kFar) > idx);
      const cv::v_float32x4 before = i > 0 ? p : inf;
      const cv::v_float32x4 ba_else = cv::v_select(was_prev, v, ba);
      const cv::v_float32x4 fa_else = cv::v_select(beyond, cv::v_select(v < fa, v, fa), fa);
      bb = cv::v_select(better, before, bb);
      b = cv::v_select(better, v, b);
      ba = cv::v_select(better, inf, ba_else);
      idx = cv::v_select(cv::v_reinterpret_as_s32(better), cv::v_setall_s32(i), idx);
      fb = cv::v_select(better, lag, fb);
      fa = cv::v_select(better, inf, fa_else);
      acc = acc + v;
    }
  };
#endif

  // Pixel x's step for frame i's cost v (p: frame i − 1's cost, p3: frame i − 3's).
  static void step(int i, float v, float p, float p3, const Row& r, int x) {
    r.lag[x] = std::min(r.lag[x], p3);  // least cost of frames 0 … i − kFar − 1
    if (v < r.b[x]) {
      r.bb[x] = i > 0 ? p : kInf;
      r.b[x] = v;
      r.ba[x] = kInf;
      r.idx[x] = i;
      r.fb[x] = r.lag[x];
      r.fa[x] = kInf;
    } else {
      if (r.idx[x] == i - 1) r.ba[x] = v;
      if (i - r.idx[x] > kFar) r.fa[x] = std::min(r.fa[x], v);
    }
    r.acc[x] += v;
  }

  // One row of add_row with the far cost tracked; four lanes at a time with OpenCV's universal
  // intrinsics, the rest one by one.
  static void add_tracking_far(int i, float sign, const Row& r, int n) {
    int x = 0;
#if CV_SIMD128
    const cv::v_float32x4 vsign = cv::v_setall_f32(sign);
    for (; x + 4 <= n; x += 4) {
      Lanes l;
      l.load(r, x);
      const cv::v_float32x4 v = vsign * cv::v_load(r.s + x);
      l.step(i, v, cv::v_load(r.p + x), cv::v_load(r.p3 + x));
      l.store(r, x);
      cv::v_store(r.p3 + x, v);
    }
#endif
    for (; x < n; ++x) {
      const float v = sign * r.s[x];
      step(i, v, r.p[x], r.p3[x], r, x);
      r.p3[x] = v;
    }
  }

  // Frames i (r.s) and i + 1 (`s_next`) on one row: frame i's cost is frame i + 1's p, and
  // `p2` (frame i − 2's cost) is frame i + 1's p3, which frame i + 1's cost then replaces.
  static void add_two_tracking_far(int i, const Row& r, const float* s_next, float* p2, int n) {
    int x = 0;
#if CV_SIMD128
    for (; x + 4 <= n; x += 4) {
      Lanes l;
      l.load(r, x);
      const cv::v_float32x4 v = cv::v_load(r.s + x), v_next = cv::v_load(s_next + x);
      l.step(i, v, cv::v_load(r.p + x), cv::v_load(r.p3 + x));
      l.step(i + 1, v_next, v, cv::v_load(p2 + x));
      l.store(r, x);
      cv::v_store(r.p3 + x, v);
      cv::v_store(p2 + x, v_next);
    }
#endif
    for (; x < n; ++x) {
      const float v = r.s[x], v_next = s_next[x];
      step(i, v, r.p[x], r.p3[x], r, x);
      step(i + 1, v_next, v, p2[x], r, x);
      r.p3[x] = v;
      p2[x] = v_next;
    }
  }

  static constexpr float kInf = std::numeric_limits<float>::infinity();
  ScaleIndexMap& out_;
  int begin_, end_;
  bool track_far_;
  cv::Mat recent_[3];  // the last costs: [0] only, or three in rotation when tracking the far cost
  cv::Mat sum_, best_frame_, best_, before_, after_;
  cv::Mat lagged_min_, far_before_, far_after_;
};

}  // namespace psfcam::pipeline::sweep::detail
