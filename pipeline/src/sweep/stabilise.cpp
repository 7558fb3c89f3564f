#include "psfcam/pipeline/sweep/stabilise.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <numbers>
#include <numeric>
#include <opencv2/calib3d.hpp>
#include <opencv2/core/hal/intrin.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>
#include <vector>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {

namespace {

constexpr int kModelCount = 5;

cv::Matx33d to_3x3(const cv::Mat& m) {
  cv::Matx33d out = cv::Matx33d::eye();
  if (m.empty()) return out;
  for (int r = 0; r < m.rows; ++r)
    for (int c = 0; c < 3; ++c) out(r, c) = m.at<double>(r, c);
  return out;
}

double clipped_rss(const cv::Matx33d& t, const std::vector<cv::Point2f>& from,
                   const std::vector<cv::Point2f>& to, double clip_px, int* inliers = nullptr) {
  const double clip2 = clip_px * clip_px;
  double rss = 0.0;
  int in = 0;
  for (std::size_t i = 0; i < from.size(); ++i) {
    const cv::Vec3d p = t * cv::Vec3d(from[i].x, from[i].y, 1.0);
    const double w = std::abs(p[2]) > 1e-12 ? p[2] : 1e-12;
    const double dx = p[0] / w - to[i].x;
    const double dy = p[1] / w - to[i].y;
    rss += std::min(dx * dx + dy * dy, clip2);
    in += dx * dx + dy * dy < clip2;
  }
  if (inliers) *inliers = in;
  return rss;
}

// Robust translation: component-wise median, then the mean of the points within the clip radius.
cv::Matx33d fit_translation(const std::vector<cv::Point2f>& from, const std::vector<cv::Point2f>& to,
                            double clip_px) {
  std::vector<double> dx(from.size()), dy(from.size());
  for (std::size_t i = 0; i < from.size(); ++i) {
    dx[i] = to[i].x - from[i].x;
    dy[i] = to[i].y - from[i].y;
  }
  auto median = [](std::vector<double> v) {
    std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
    return v[v.size() / 2];
  };
  const double mx = median(dx), my = median(dy);
  double sx = 0.0, sy = 0.0;
  int n = 0;
  for (std::size_t i = 0; i < from.size(); ++i) {
    if (std::hypot(dx[i] - mx, dy[i] - my) <= clip_px) {
      sx += dx[i];
      sy += dy[i];
      ++n;
    }
  }
  cv::Matx33d t = cv::Matx33d::eye();
  t(0, 2) = n > 0 ? sx / n : mx;
  t(1, 2) = n > 0 ? sy / n : my;
  return t;
}

}  // namespace

const char* to_string(MotionModel model) {
  switch (model) {
    case MotionModel::identity:
      return "identity";
    case MotionModel::translation:
      return "translation";
    case MotionModel::similarity:
      return "similarity";
    case MotionModel::affine:
      return "affine";
    case MotionModel::homography:
      return "homography";
  }
  return "identity";
}

std::optional<MotionModel> motion_model_from_string(const std::string& name) {
  for (int i = 0; i < kModelCount; ++i) {
    const auto m = static_cast<MotionModel>(i);
    if (name == to_string(m)) return m;
  }
  return std::nullopt;
}

int parameter_count(MotionModel model) { return 2 * static_cast<int>(model); }

std::vector<MotionFit> fit_motion_models(const std::vector<cv::Point2f>& from,
                                         const std::vector<cv::Point2f>& to, double residual_clip_px) {
  std::vector<MotionFit> fits(kModelCount);
  const int n = static_cast<int>(from.size());
  for (int i = 0; i < kModelCount; ++i) {
    fits[static_cast<std::size_t>(i)].model = static_cast<MotionModel>(i);
    fits[static_cast<std::size_t>(i)].points = n;
  }
  if (n >= 1) fits[1].transform = fit_translation(from, to, residual_clip_px);
  // RANSAC thresholds equal the clip radius, so inliers and the robust residual agree.
  if (n >= 3) {
    fits[2].transform = to_3x3(
        cv::estimateAffinePartial2D(from, to, cv::noArray(), cv::RANSAC, residual_clip_px, 2000, 0.995, 10));
    fits[3].transform =
        to_3x3(cv::estimateAffine2D(from, to, cv::noArray(), cv::RANSAC, residual_clip_px, 2000, 0.995, 10));
  }
  if (n >= 5) {
    cv::Mat h = cv::findHomography(from, to, cv::RANSAC, residual_clip_px, cv::noArray(), 2000, 0.995);
    if (!h.empty()) fits[4].transform = to_3x3(h);
  }
  for (auto& f : fits) f.clipped_rss_px2 = clipped_rss(f.transform, from, to, residual_clip_px, &f.inliers);
  // Each model contains the one below it: where RANSAC found a worse fit than the lower order
  // (or failed), the lower-order transform is the better member of the family.
  for (std::size_t i = 2; i < fits.size(); ++i) {
    if (fits[i - 1].clipped_rss_px2 < fits[i].clipped_rss_px2) {
      fits[i].transform = fits[i - 1].transform;
      fits[i].clipped_rss_px2 = fits[i - 1].clipped_rss_px2;
      fits[i].inliers = fits[i - 1].inliers;
    }
  }
  return fits;
}

MotionModel choose_motion_model(const std::vector<std::vector<MotionFit>>& fits, double tracking_precision_px,
                                std::vector<double>* bic_per_model) {
  std::vector<double> bic(kModelCount, 0.0);
  // Below the tracking precision residual differences are noise, not model error.
  const double kVarianceFloor = std::max(tracking_precision_px * tracking_precision_px, 1e-12);
  for (const auto& pair : fits) {
    for (const auto& f : pair) {
      const double n = 2.0 * f.points;
      if (n < 1.0) continue;
      const double variance = std::max(f.clipped_rss_px2 / n, kVarianceFloor);
      bic[static_cast<std::size_t>(f.model)] +=
          n * std::log(variance) + parameter_count(f.model) * std::log(n);
    }
  }
  int best = 0;
  for (int i = 1; i < kModelCount; ++i)
    if (bic[static_cast<std::size_t>(i)] < bic[static_cast<std::size_t>(best)]) best = i;
  if (bic_per_model) *bic_per_model = bic;
  return static_cast<MotionModel>(best);
}

namespace {

constexpr int kLkLevels = 3;
const cv::Size kLkWindow(21, 21);

// Fewer tracks than this cannot fit a neighbour pair's motion.
constexpr int kMinTracksPerPair = 8;

// A frame as the tracker sees it: reduced by the tracking downscale, stretched to 8 bits with the
// stack's common range (LK assumes brightness constancy, so neighbours must share one mapping) and
// its LK pyramid built once, for the pair before it and the pair after it.
struct TrackingFrame {
  cv::Mat grey8;
  std::vector<cv::Mat> pyramid;
};

// The reduction tracking works at (tracking_downscale: 2, else 1) and the size it gives a frame
// (cv::pyrDown's).
int tracking_down(const StabiliseParams& params) { return params.tracking_downscale == 2 ? 2 : 1; }

cv::Size tracking_size(cv::Size frame_size, const StabiliseParams& params) {
  return tracking_down(params) == 2 ? cv::Size((frame_size.width + 1) / 2, (frame_size.height + 1) / 2)
                                    : frame_size;
}

cv::Mat reduce_for_tracking(const cv::Mat& frame, int down) {
  if (down != 2) return frame;
  cv::Mat small;
  cv::pyrDown(frame, small);
  return small;
}

// `t`: empty, or buffers of an earlier call on a frame of this size, which are written in place.
void make_tracking_frame(const cv::Mat& reduced, double lo, double hi, TrackingFrame& t) {
  const double scale = hi > lo ? 255.0 / (hi - lo) : 255.0;
  reduced.convertTo(t.grey8, CV_8U, scale, -lo * scale);
  // Without the derivative images (4 bytes a pixel per level, 54 MB for 28 frames at 1.3 MP):
  // LK computes them itself from the images, with the same Scharr filter.
  cv::buildOpticalFlowPyramid(t.grey8, t.pyramid, kLkWindow, kLkLevels, false);
}

TrackingFrame tracking_frame(const cv::Mat& reduced, double lo, double hi) {
  TrackingFrame t;
  make_tracking_frame(reduced, lo, hi, t);
  return t;
}

// The largest displacement (px) of a frame corner under a neighbour transform.
double corner_step_px(const cv::Matx33d& t, cv::Size sz) {
  double m = 0.0;
  for (const cv::Vec3d& c :
       {cv::Vec3d(0, 0, 1), cv::Vec3d(sz.width - 1.0, 0, 1), cv::Vec3d(0, sz.height - 1.0, 1),
        cv::Vec3d(sz.width - 1.0, sz.height - 1.0, 1)}) {
    const cv::Vec3d p = t * c;
    const double w = std::abs(p[2]) > 1e-12 ? p[2] : 1e-12;
    m = std::max(m, std::hypot(p[0] / w - c[0], p[1] / w - c[1]));
  }
  return m;
}

// The translation of `to` against `from` (px at full size: a point p of `from` is at p + shift
// in `to`) by enhanced-correlation (ECC) alignment of the whole tracking images, and the
// correlation coefficient it reaches (−1..1). Dense, so it holds on weak or defocused texture where
// too few corners track; the fallback for a neighbour pair the tracks do not explain. A pair that
// does not converge reports response 0.
struct DenseShift {
  cv::Point2d shift;
  double response = 0.0;
  double response_unmoved = 0.0;  // the correlation with no shift
};

DenseShift dense_shift(const TrackingFrame& from, const TrackingFrame& to, int down) {
  cv::Mat a, b;
  from.grey8.convertTo(a, CV_32F, 1.0 / 255.0);
  to.grey8.convertTo(b, CV_32F, 1.0 / 255.0);
  // ECC warps its input image onto the template: template = to, input = from, so the warp maps a
  // point of `to` to its place in `from` (x_from = x_to + w): the shift is −w.
  cv::Mat warp = cv::Mat::eye(2, 3, CV_32F);
  DenseShift out;
  try {
    out.response_unmoved = cv::computeECC(b, a);
    out.response = cv::findTransformECC(
        b, a, warp, cv::MOTION_TRANSLATION,
        cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 50, 1e-4), cv::noArray(), 5);
  } catch (const cv::Exception&) {
    return DenseShift{};  // did not converge
  }
  out.shift = cv::Point2d(-warp.at<float>(0, 2), -warp.at<float>(1, 2)) * static_cast<double>(down);
  return out;
}

std::vector<cv::Point2f> tracking_corners(const TrackingFrame& t, int max_features) {
  std::vector<cv::Point2f> corners;
  cv::goodFeaturesToTrack(t.grey8, corners, max_features, 0.01, 8.0, cv::noArray(), 7);
  return corners;
}

// Local sharpness on a coarse grid: the Laplacian's energy averaged over cells of kSharpnessCell²
// tracking pixels (16 px at full size with the default reduction).
constexpr int kSharpnessCell = 8;

cv::Mat local_sharpness(const cv::Mat& reduced) {
  thread_local cv::Mat lap;  // reused: a live push makes one per frame
  cv::Laplacian(reduced, lap, CV_32F);
  cv::multiply(lap, lap, lap);
  cv::Mat cells;
  cv::resize(lap, cells,
             cv::Size((reduced.cols + kSharpnessCell - 1) / kSharpnessCell,
                      (reduced.rows + kSharpnessCell - 1) / kSharpnessCell),
             0, 0, cv::INTER_AREA);
  return cells;
}

// The corners of a pair where one of its frames is near the sharpest any frame is there
// (StabiliseParams::focus_fraction); at least `min_keep` of them, the sharpest first.
std::vector<cv::Point2f> focus_gated_corners(const std::vector<cv::Point2f>& corners, const cv::Mat& sharp_a,
                                             const cv::Mat& sharp_b, const cv::Mat& sharp_max,
                                             double fraction, int min_keep) {
  if (fraction <= 0.0) return corners;
  std::vector<std::pair<float, std::size_t>> ranked;
  ranked.reserve(corners.size());
  for (std::size_t i = 0; i < corners.size(); ++i) {
    const int cx = std::clamp(static_cast<int>(corners[i].x) / kSharpnessCell, 0, sharp_max.cols - 1);
    const int cy = std::clamp(static_cast<int>(corners[i].y) / kSharpnessCell, 0, sharp_max.rows - 1);
    const float best = sharp_max.at<float>(cy, cx);
    const float here = std::max(sharp_a.at<float>(cy, cx), sharp_b.at<float>(cy, cx));
    ranked.emplace_back(best > 0.0f ? here / best : 1.0f, i);
  }
  std::stable_sort(ranked.begin(), ranked.end(),
                   [](const auto& x, const auto& y) { return x.first > y.first; });
  std::vector<cv::Point2f> kept;
  for (std::size_t j = 0; j < ranked.size(); ++j) {
    if (ranked[j].first < fraction && static_cast<int>(j) >= min_keep) break;
    kept.push_back(corners[ranked[j].second]);
  }
  return kept;
}

// Forward–backward LK from `a` to `b` for the corners of `a`; points in full-resolution pixels.
void track_pair(const TrackingFrame& a, const TrackingFrame& b, const std::vector<cv::Point2f>& corners,
                int down, std::vector<cv::Point2f>& from_points, std::vector<cv::Point2f>& to_points) {
  from_points.clear();
  to_points.clear();
  if (corners.size() < 3) return;
  std::vector<cv::Point2f> forward, backward;
  std::vector<unsigned char> ok_f, ok_b;
  std::vector<float> err;
  const cv::TermCriteria term(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 30, 0.01);
  cv::calcOpticalFlowPyrLK(a.pyramid, b.pyramid, corners, forward, ok_f, err, kLkWindow, kLkLevels, term);
  cv::calcOpticalFlowPyrLK(b.pyramid, a.pyramid, forward, backward, ok_b, err, kLkWindow, kLkLevels, term);
  // Forward–backward check: a track that does not return to its start is discarded (defocus can
  // smear a corner until LK slides along an edge).
  constexpr float kMaxRoundTripPx = 0.5f;
  for (std::size_t i = 0; i < corners.size(); ++i) {
    if (!ok_f[i] || !ok_b[i]) continue;
    const cv::Point2f d = backward[i] - corners[i];
    if (d.x * d.x + d.y * d.y > kMaxRoundTripPx * kMaxRoundTripPx) continue;
    from_points.push_back(corners[i] * static_cast<float>(down));
    to_points.push_back(forward[i] * static_cast<float>(down));
  }
}

// Cubic-convolution weights (a = −0.75, OpenCV's INTER_CUBIC) for the taps at −1, 0, 1, 2 around
// a sample `frac` ∈ [0, 1) past the integer position.
std::array<float, 4> cubic_weights(double frac) {
  constexpr double a = -0.75;
  const double x = frac;
  std::array<float, 4> w{};
  w[0] = static_cast<float>(((a * (x + 1) - 5 * a) * (x + 1) + 8 * a) * (x + 1) - 4 * a);
  w[1] = static_cast<float>(((a + 2) * x - (a + 3)) * x * x + 1);
  w[2] = static_cast<float>(((a + 2) * (1 - x) - (a + 3)) * (1 - x) * (1 - x) + 1);
  w[3] = 1.0f - w[0] - w[1] - w[2];
  return w;
}

// Lanczos-4 weights for the 8 taps at −3 … 4 around a sample `frac` ∈ [0, 1) past the integer
// position, normalised to sum 1 (a flat image stays flat).
std::array<float, 8> lanczos4_weights(double frac) {
  constexpr double a = 4.0;
  std::array<double, 8> w{};
  double sum = 0.0;
  for (int j = -3; j <= 4; ++j) {
    const double x = j - frac;
    double v = 1.0;
    if (std::abs(x) > 1e-9) {
      const double px = std::numbers::pi * x;
      v = a * std::sin(px) * std::sin(px / a) / (px * px);
    }
    w[static_cast<std::size_t>(j + 3)] = v;
    sum += v;
  }
  std::array<float, 8> out{};
  for (std::size_t k = 0; k < 8; ++k) out[k] = static_cast<float>(w[k] / sum);
  return out;
}

// out(x, y) = Σ_j Σ_i ky[j]·kx[i]·frame(x + wx + first + i, y + wy + first + j), the frame's
// coordinates clamped to it (a replicated border): the whole-pixel part of the shift (wx, wy) and
// the interpolation's taps (first … first + taps − 1) read the frame where they fall, so no padded
// copy of the frame is made (a copy of the whole frame per warp was an eighth of the stabiliser's
// time on a shaken stack). Each output row is the vertical taps over the frame's rows, then the
// horizontal taps over that row extended by its edge values; four lanes at a time with OpenCV's
// universal intrinsics (SSE2 on x86-64, NEON on AArch64), the taps summed in the same order in
// the lanes and in the scalar tail. `out` must not share `frame`'s pixels (it is written row by
// row while the frame's later rows are still read); if it does, it gets a buffer of its own.
void shift_clamped(const cv::Mat& frame, int wx, int wy, int first, const float* kx, const float* ky,
                   int taps, cv::Mat& out) {
  if (frame.type() != CV_32FC1 || frame.empty())
    throw PipelineError("frame", "shift: the frame must be a non-empty CV_32FC1 image");
  const int rows = frame.rows, cols = frame.cols;
  if (!out.empty() && out.datastart == frame.datastart) {
    cv::Mat own;  // `out` may be `frame` itself: the result goes to a buffer of its own first
    shift_clamped(frame, wx, wy, first, kx, ky, taps, own);
    out = own;
    return;
  }
  out.create(frame.size(), CV_32F);
  std::vector<float> vrow(static_cast<std::size_t>(cols));
  std::vector<float> ext(static_cast<std::size_t>(cols + taps));
  std::vector<const float*> src(static_cast<std::size_t>(taps));
  for (int y = 0; y < rows; ++y) {
    for (int j = 0; j < taps; ++j)
      src[static_cast<std::size_t>(j)] = frame.ptr<float>(std::clamp(y + wy + first + j, 0, rows - 1));
    int c = 0;
#if CV_SIMD128
    for (; c + 4 <= cols; c += 4) {
      cv::v_float32x4 acc = cv::v_setall_f32(ky[0]) * cv::v_load(src[0] + c);
      for (int j = 1; j < taps; ++j)
        acc = acc + cv::v_setall_f32(ky[j]) * cv::v_load(src[static_cast<std::size_t>(j)] + c);
      cv::v_store(vrow.data() + c, acc);
    }
#endif
    for (; c < cols; ++c) {
      float acc = ky[0] * src[0][c];
      for (int j = 1; j < taps; ++j) acc = acc + ky[j] * src[static_cast<std::size_t>(j)][c];
      vrow[static_cast<std::size_t>(c)] = acc;
    }
    // ext[u] is the row at column u + wx + first, clamped.
    for (int u = 0; u < cols + taps - 1; ++u)
      ext[static_cast<std::size_t>(u)] =
          vrow[static_cast<std::size_t>(std::clamp(u + wx + first, 0, cols - 1))];
    float* o = out.ptr<float>(y);
    int x = 0;
#if CV_SIMD128
    for (; x + 4 <= cols; x += 4) {
      cv::v_float32x4 acc = cv::v_setall_f32(kx[0]) * cv::v_load(ext.data() + x);
      for (int i = 1; i < taps; ++i) acc = acc + cv::v_setall_f32(kx[i]) * cv::v_load(ext.data() + x + i);
      cv::v_store(o + x, acc);
    }
#endif
    for (; x < cols; ++x) {
      float acc = kx[0] * ext[static_cast<std::size_t>(x)];
      for (int i = 1; i < taps; ++i) acc = acc + kx[i] * ext[static_cast<std::size_t>(x + i)];
      o[x] = acc;
    }
  }
}

// out(x, y) = frame(x − dx, y − dy), replicated borders, with the interpolation's 4 (cubic) or 8
// (Lanczos-4) taps per axis whatever the size of the shift.
void shift_separable(const cv::Mat& frame, double dx, double dy, cv::Mat& out, bool lanczos) {
  const double sx = -dx, sy = -dy;  // the warp samples the source at x + s
  const int wx = static_cast<int>(std::floor(sx)), wy = static_cast<int>(std::floor(sy));
  if (lanczos) {
    const auto kx = lanczos4_weights(sx - wx), ky = lanczos4_weights(sy - wy);
    shift_clamped(frame, wx, wy, -3, kx.data(), ky.data(), 8, out);
  } else {
    const auto kx = cubic_weights(sx - wx), ky = cubic_weights(sy - wy);
    shift_clamped(frame, wx, wy, -1, kx.data(), ky.data(), 4, out);
  }
}

}  // namespace

void shift_bicubic(const cv::Mat& frame, double dx, double dy, cv::Mat& out) {
  // Separable: two short 1-D passes instead of a general warp's per-pixel 4×4 gather. The same
  // interpolation as warpAffine(…, INTER_CUBIC, BORDER_REPLICATE) for a pure translation, without
  // its 1/32 px table quantisation.
  shift_separable(frame, dx, dy, out, false);
}

void shift_lanczos4(const cv::Mat& frame, double dx, double dy, cv::Mat& out) {
  shift_separable(frame, dx, dy, out, true);
}

void allocate_tracking_buffers(cv::Size frame_size, const StabiliseParams& params, TrackingPrep& into) {
  const cv::Mat blank(tracking_size(frame_size, params), CV_32F, cv::Scalar(0));
  if (tracking_down(params) == 2) into.reduced = blank.clone();
  // A pyramid as the stage builds it, of a blank frame: the same buffers, written (so faulted in).
  TrackingFrame t;
  make_tracking_frame(blank, 0.0, 1.0, t);
  into.grey8 = t.grey8;
  into.pyramid = std::move(t.pyramid);
}

void warm_up_corner_detector(cv::Size frame_size, const StabiliseParams& params) {
  const cv::Mat blank(tracking_size(frame_size, params), CV_8U, cv::Scalar(0));
  // As many at once as the stage runs, so that each of its threads finds a set of buffers.
  cv::parallel_for_(
      cv::Range(0, std::max(1, cv::getNumThreads())),
      [&](const cv::Range& range) {
        for (int i = range.start; i < range.end; ++i) {
          std::vector<cv::Point2f> corners;
          cv::goodFeaturesToTrack(blank, corners, params.max_features, 0.01, 8.0, cv::noArray(), 7);
        }
      },
      std::max(1, cv::getNumThreads()));
}

void prepare_tracking_frame(const cv::Mat& frame, const StabiliseParams& params, TrackingPrep& into) {
  into.down = tracking_down(params);
  into.gate = params.focus_fraction > 0.0;
  into.frame_size = frame.size();
  const cv::Mat* reduced = &frame;
  if (into.down == 2) {
    cv::pyrDown(frame, into.reduced);
    reduced = &into.reduced;
  } else {
    into.reduced.release();
  }
  cv::minMaxLoc(*reduced, &into.lo, &into.hi);
  if (into.gate)
    into.sharpness = local_sharpness(*reduced);
  else
    into.sharpness.release();
}

void track_neighbour_points(const cv::Mat& from, const cv::Mat& to, const StabiliseParams& params,
                            std::vector<cv::Point2f>& from_points, std::vector<cv::Point2f>& to_points) {
  const int down = tracking_down(params);
  const cv::Mat a = reduce_for_tracking(from, down), b = reduce_for_tracking(to, down);
  // LK and the corner detector work on 8-bit images; stretch to the frame's own range first.
  double lo = 0.0, hi = 1.0;
  cv::minMaxLoc(a, &lo, &hi);
  const TrackingFrame ta = tracking_frame(a, lo, hi), tb = tracking_frame(b, lo, hi);
  track_pair(ta, tb, tracking_corners(ta, params.max_features), down, from_points, to_points);
}

namespace {

// The model params.stabilise forces (nullopt for "auto"); throws for an unknown mode or
// interpolation. The caller has already returned for "off".
std::optional<MotionModel> forced_motion_model(const StabiliseParams& params) {
  if (params.interpolation != "lanczos4" && params.interpolation != "cubic")
    throw PipelineError("params.stabilise_interpolation",
                        "must be lanczos4 or cubic, got '" + params.interpolation + "'");
  if (params.mode == "auto") return std::nullopt;
  const std::optional<MotionModel> forced = motion_model_from_string(params.mode);
  if (!forced)
    throw PipelineError("params.stabilise",
                        "stabilise must be auto, off, identity, translation, similarity, affine or "
                        "homography, got '" +
                            params.mode + "'");
  return forced;
}

// The whole stack as the tracker sees it: each frame's TrackingFrame (one stretch for the stack),
// the corners of every frame but the last and, with the focus gate, each frame's local sharpness
// and the largest any frame has.
struct TrackingStack {
  int down = 1;
  bool gate = false;
  std::vector<cv::Mat> reduced;  // each frame through cv::pyrDown (down = 2 only)
  std::vector<TrackingFrame> frames;
  std::vector<std::vector<cv::Point2f>> corners;
  std::vector<cv::Mat> sharpness;
  cv::Mat sharpness_max;
};

// A prep made with the run's reduction and gate, for a frame of this size.
bool prep_fits(const TrackingPrep& p, const StabiliseParams& params, cv::Size frame_size) {
  const int down = tracking_down(params);
  return p.down == down && p.gate == (params.focus_fraction > 0.0) && p.frame_size == frame_size &&
         (down != 2 || (!p.reduced.empty() && p.reduced.type() == CV_32FC1)) &&
         (!p.gate || !p.sharpness.empty());
}

// Every frame is reduced, stretched and given its LK pyramid once (each frame serves the pair
// before it and the pair after it), on both cores; the per-frame half comes from `prepared` where
// a live capture made it. Only the final warp touches the full-size frames again.
TrackingStack prepare_tracking(const std::vector<cv::Mat>& frames, const StabiliseParams& params,
                               std::vector<TrackingPrep>& prepared, int& given) {
  const int n = static_cast<int>(frames.size());
  TrackingStack stack;
  stack.down = tracking_down(params);
  stack.gate = params.focus_fraction > 0.0;
  std::vector<cv::Mat>& reduced = stack.reduced;
  reduced.resize(static_cast<std::size_t>(n));
  std::vector<cv::Mat>& sharpness = stack.sharpness;
  sharpness.resize(static_cast<std::size_t>(n));
  std::vector<double> lows(static_cast<std::size_t>(n)), highs(static_cast<std::size_t>(n));
  prepared.resize(static_cast<std::size_t>(n));
  stack.frames.resize(static_cast<std::size_t>(n));
  std::vector<char> fits(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i)
    fits[static_cast<std::size_t>(i)] =
        prep_fits(prepared[static_cast<std::size_t>(i)], params, frames[static_cast<std::size_t>(i)].size());
  given = static_cast<int>(std::count(fits.begin(), fits.end(), 1));
  cv::parallel_for_(
      cv::Range(0, n),
      [&](const cv::Range& range) {
        for (int i = range.start; i < range.end; ++i) {
          const auto k = static_cast<std::size_t>(i);
          TrackingPrep& prep = prepared[k];
          if (!fits[k]) prepare_tracking_frame(frames[k], params, prep);
          reduced[k] = prep.reduced.empty() ? frames[k] : prep.reduced;
          lows[k] = prep.lo;
          highs[k] = prep.hi;
          sharpness[k] = prep.sharpness;
          // Buffers allocated before the frames came: the 8-bit image and pyramid are written there.
          stack.frames[k].grey8 = prep.grey8;
          stack.frames[k].pyramid = std::move(prep.pyramid);
        }
      },
      cv::getNumThreads());
  prepared.clear();
  if (stack.gate) {
    stack.sharpness_max = sharpness.front().clone();
    for (const auto& s : sharpness) cv::max(stack.sharpness_max, s, stack.sharpness_max);
  }
  // One stretch for the whole stack: the in-focus frames bound it, the blurred ones sit inside.
  const double lo = *std::min_element(lows.begin(), lows.end());
  const double hi = *std::max_element(highs.begin(), highs.end());
  stack.corners.resize(static_cast<std::size_t>(n));
  cv::parallel_for_(
      cv::Range(0, n),
      [&](const cv::Range& range) {
        for (int i = range.start; i < range.end; ++i) {
          const auto k = static_cast<std::size_t>(i);
          make_tracking_frame(reduced[k], lo, hi, stack.frames[k]);
          if (stack.down != 2) reduced[k].release();  // the frame itself
          if (i + 1 < n) stack.corners[k] = tracking_corners(stack.frames[k], params.max_features);
        }
      },
      cv::getNumThreads());
  return stack;
}

// Per neighbour pair (i, i+1): every motion model fitted to its tracks, the corners detected and
// the points tracked, and the dense shift where the tracks do not explain the pair.
struct PairMotion {
  std::vector<std::vector<MotionFit>> fits;
  std::vector<int> tracked, detected;
  std::vector<std::optional<DenseShift>> dense;
};

// Too few tracks, or too few of them within the clip radius of the fit.
bool poorly_tracked(const MotionFit& f, const StabiliseParams& params) {
  return f.points < kMinTracksPerPair || f.inliers < params.min_inlier_fraction * std::max(1, f.points);
}

// The shift must correlate well and explain at least half of what the unmoved pair leaves
// unexplained (1 − ρ): ECC also locks onto an object moving before a still background.
bool dense_trusted(const std::optional<DenseShift>& dense, const StabiliseParams& params) {
  return dense && dense->response >= params.dense_min_response &&
         1.0 - dense->response <= 0.5 * (1.0 - dense->response_unmoved) &&
         std::hypot(dense->shift.x, dense->shift.y) <= params.max_step_px;
}

// The neighbour pairs are independent: each is focus-gated, tracked and fitted on both cores, taken
// one by one (the gate leaves its corners in `stack.corners`).
PairMotion track_and_fit_pairs(TrackingStack& stack, const StabiliseParams& params) {
  const int n = static_cast<int>(stack.frames.size());
  const auto pairs = static_cast<std::size_t>(n - 1);
  PairMotion m;
  m.fits.resize(pairs);
  m.tracked.assign(pairs, 0);
  m.detected.assign(pairs, 0);
  m.dense.resize(pairs);
  cv::parallel_for_(
      cv::Range(0, n - 1),
      [&](const cv::Range& range) {
        std::vector<cv::Point2f> a, b;
        for (int i = range.start; i < range.end; ++i) {
          const auto k = static_cast<std::size_t>(i);
          auto& corners = stack.corners[k];
          m.detected[k] = static_cast<int>(corners.size());
          if (stack.gate)
            corners =
                focus_gated_corners(corners, stack.sharpness[k], stack.sharpness[k + 1], stack.sharpness_max,
                                    params.focus_fraction, params.min_gated_tracks);
          track_pair(stack.frames[k], stack.frames[k + 1], corners, stack.down, a, b);
          m.tracked[k] = static_cast<int>(a.size());
          m.fits[k] = fit_motion_models(a, b, params.residual_clip_px);
          if (params.dense_fallback &&
              poorly_tracked(m.fits[k][static_cast<std::size_t>(MotionModel::translation)], params))
            m.dense[k] = dense_shift(stack.frames[k], stack.frames[k + 1], stack.down);
        }
      },
      n - 1);  // a pair per task: the dense fallback (20–50 ms a pair) gathers at one end of the sweep

  return m;
}

// The stack's motion model: the lowest total BIC over the neighbour pairs, or the one
// params.stabilise forces; identity when a pair with too few tracks has no trusted dense shift
// (it cannot be fitted, so the stack stays unregistered). Records the choice, its reason, the BIC
// per model and the tracking figures.
MotionModel choose_stack_model(const PairMotion& pairs, const std::vector<std::vector<cv::Point2f>>& corners,
                               std::optional<MotionModel> forced, const StabiliseParams& params,
                               StageReport& report) {
  const int pair_count = static_cast<int>(pairs.fits.size());
  const int min_tracked = *std::min_element(pairs.tracked.begin(), pairs.tracked.end());
  std::vector<double> bic;
  MotionModel model = choose_motion_model(pairs.fits, params.tracking_precision_px, &bic);
  std::string reason = "lowest total BIC over neighbour pairs";
  if (forced) {
    model = *forced;
    reason = "forced by params.stabilise";
  }
  bool weak_pair_unexplained = false;
  for (std::size_t k = 0; k < pairs.tracked.size(); ++k)
    if (pairs.tracked[k] < kMinTracksPerPair && !dense_trusted(pairs.dense[k], params))
      weak_pair_unexplained = true;
  if (weak_pair_unexplained && model != MotionModel::identity) {
    reason = "too few tracked features (" + std::to_string(min_tracked) + " in the weakest pair, need " +
             std::to_string(kMinTracksPerPair) + "); frames left unregistered";
    model = MotionModel::identity;
  }
  report.model["motion_model"] = to_string(model);
  report.model["reason"] = reason;
  nlohmann::json bic_json = nlohmann::json::object();
  for (int i = 0; i < kModelCount; ++i)
    bic_json[to_string(static_cast<MotionModel>(i))] = bic[static_cast<std::size_t>(i)];
  report.model["bic"] = bic_json;
  report.metrics["tracked_points_min"] = min_tracked;
  std::size_t gated = 0;
  for (const auto& c : corners) gated += c.size();
  report.metrics["corners_detected_mean"] =
      static_cast<double>(std::accumulate(pairs.detected.begin(), pairs.detected.end(), 0)) /
      std::max(1, pair_count);
  report.metrics["corners_in_focus_mean"] = static_cast<double>(gated) / std::max(1, pair_count);
  report.model["focus_fraction"] = params.focus_fraction;
  report.metrics["tracked_points_mean"] =
      static_cast<double>(std::accumulate(pairs.tracked.begin(), pairs.tracked.end(), 0)) /
      std::max(1, pair_count);
  return model;
}

// Under a registering model, each pair's transform is checked before chaining: a well-tracked pair
// that steps a frame corner beyond max_step_px becomes identity; a poorly tracked one takes its
// trusted dense shift, or identity without one. Records the counts and the dense alignments.
void screen_pair_transforms(PairMotion& pairs, MotionModel model, cv::Size frame_size,
                            const StabiliseParams& params, StageReport& report) {
  const auto mi = static_cast<std::size_t>(model);
  int unregistered = 0, densely_registered = 0;
  nlohmann::json dense_json = nlohmann::json::array();
  int beyond_step = 0;
  if (model != MotionModel::identity) {
    for (std::size_t k = 0; k < pairs.fits.size(); ++k) {
      auto& f = pairs.fits[k][mi];
      const auto& dense = pairs.dense[k];
      if (!poorly_tracked(f, params) && corner_step_px(f.transform, frame_size) > params.max_step_px) {
        f.transform = cv::Matx33d::eye();
        ++beyond_step;
        ++unregistered;
        continue;
      }
      if (!poorly_tracked(f, params)) continue;
      if (dense_trusted(dense, params)) {
        f.transform = cv::Matx33d(1, 0, dense->shift.x, 0, 1, dense->shift.y, 0, 0, 1);
        ++densely_registered;
      } else {
        f.transform = cv::Matx33d::eye();
        ++unregistered;
      }
      if (dense)
        dense_json.push_back({{"pair", k},
                              {"shift_px", {dense->shift.x, dense->shift.y}},
                              {"response", dense->response},
                              {"response_unmoved", dense->response_unmoved},
                              {"used", dense_trusted(dense, params)}});
    }
  }
  report.metrics["pairs_unregistered"] = unregistered;
  report.metrics["pairs_beyond_max_step"] = beyond_step;
  report.metrics["pairs_densely_registered"] = densely_registered;
  if (!dense_json.empty()) report.metrics["dense_registration"] = std::move(dense_json);
  report.model["dense_min_response"] = params.dense_min_response;
  report.model["max_step_px"] = params.max_step_px;
  report.model["min_inlier_fraction"] = params.min_inlier_fraction;
}

// Chains the neighbour transforms (i → i+1) under `model` to the reference frame `ref`.
void chain_neighbour_transforms(const PairMotion& pairs, MotionModel model, int ref,
                                std::vector<cv::Matx33d>& to_reference) {
  const auto mi = static_cast<std::size_t>(model);
  const int n = static_cast<int>(to_reference.size());
  for (int i = ref - 1; i >= 0; --i)
    to_reference[static_cast<std::size_t>(i)] =
        to_reference[static_cast<std::size_t>(i + 1)] * pairs.fits[static_cast<std::size_t>(i)][mi].transform;
  for (int i = ref + 1; i < n; ++i)
    to_reference[static_cast<std::size_t>(i)] =
        to_reference[static_cast<std::size_t>(i - 1)] *
        pairs.fits[static_cast<std::size_t>(i - 1)][mi].transform.inv();
}

// The registered motion in the report: the largest shift and scale change of any frame, the
// neighbour pairs' residual under `model`, the largest displacement of an image corner and where
// each frame's centre lands on the reference.
void report_registered_motion(const PairMotion& pairs, MotionModel model,
                              const std::vector<cv::Matx33d>& to_reference, cv::Size sz,
                              StageReport& report) {
  const auto mi = static_cast<std::size_t>(model);
  double max_shift_px = 0.0, max_scale_dev = 0.0, rms_residual = 0.0;
  int residual_points = 0;
  for (const auto& pair : pairs.fits) {
    rms_residual += pair[mi].clipped_rss_px2;
    residual_points += pair[mi].points;
  }
  for (const auto& t : to_reference) {
    max_shift_px = std::max(max_shift_px, std::hypot(t(0, 2), t(1, 2)));
    max_scale_dev =
        std::max(max_scale_dev, std::abs(std::sqrt(std::abs(t(0, 0) * t(1, 1) - t(0, 1) * t(1, 0))) - 1.0));
  }
  report.metrics["max_shift_px"] = max_shift_px;
  report.metrics["max_scale_change"] = max_scale_dev;  // focus breathing
  report.metrics["neighbour_rms_residual_px"] =
      residual_points > 0 ? std::sqrt(rms_residual / residual_points) : 0.0;

  // Largest displacement of an image corner under any frame's transform (reported; the chosen
  // model is applied whatever its size: a sub-pixel shake left in costs more than the warp's
  // interpolation, and the BIC has already judged that the motion is real).
  double max_corner_px = 0.0;
  for (const auto& t : to_reference) max_corner_px = std::max(max_corner_px, corner_step_px(t, sz));
  report.metrics["max_corner_displacement_px"] = max_corner_px;
  // Where each frame's centre lands on the reference (px, 3 decimals): the registered motion, for a
  // user to compare with the rig's own record of its shake.
  nlohmann::json centre_shifts = nlohmann::json::array();
  for (const auto& t : to_reference) {
    const cv::Vec3d c((sz.width - 1) / 2.0, (sz.height - 1) / 2.0, 1.0);
    const cv::Vec3d m = t * c;
    const double w = std::abs(m[2]) > 1e-12 ? m[2] : 1e-12;
    centre_shifts.push_back(
        {std::round((m[0] / w - c[0]) * 1000.0) / 1000.0, std::round((m[1] / w - c[1]) * 1000.0) / 1000.0});
  }
  report.metrics["frame_centre_shift_px"] = std::move(centre_shifts);
}

// Warps every frame but the reference onto it, in place, on both cores: a separable shift for the
// translation model, a perspective or affine warp otherwise.
void warp_onto_reference(std::vector<cv::Mat>& frames, const std::vector<cv::Matx33d>& to_reference, int ref,
                         MotionModel model, const std::string& interpolation) {
  const bool lanczos = interpolation == "lanczos4";
  const int inter = lanczos ? cv::INTER_LANCZOS4 : cv::INTER_CUBIC;
  cv::parallel_for_(
      cv::Range(0, static_cast<int>(frames.size())),
      [&](const cv::Range& range) {
        cv::Mat warped;
        for (int i = range.start; i < range.end; ++i) {
          if (i == ref) continue;
          const cv::Matx33d& t = to_reference[static_cast<std::size_t>(i)];
          auto& f = frames[static_cast<std::size_t>(i)];
          if (model == MotionModel::translation)
            (lanczos ? shift_lanczos4 : shift_bicubic)(f, t(0, 2), t(1, 2), warped);
          else if (model == MotionModel::homography)
            cv::warpPerspective(f, warped, cv::Mat(t), f.size(), inter, cv::BORDER_REPLICATE);
          else
            cv::warpAffine(f, warped, cv::Mat(t).rowRange(0, 2), f.size(), inter, cv::BORDER_REPLICATE);
          std::swap(f, warped);
          // The swapped-out buffer may be shared with the caller's copy of the stack (Mat headers
          // share pixels): the next warp must not write into it.
          warped.release();
        }
      },
      cv::getNumThreads());
}

}  // namespace

StabiliseResult stabilise_stack(std::vector<cv::Mat> frames, const StabiliseParams& params,
                                std::vector<TrackingPrep> prepared) {
  StageTimer timer;
  StabiliseResult result;
  result.report.name = "stabilise";
  const int n = static_cast<int>(frames.size());
  if (n == 0) throw PipelineError("frames", "stabilise: empty stack");
  int ref = params.reference_frame < 0 ? n / 2 : params.reference_frame;
  if (ref >= n)
    throw PipelineError("params.reference_frame", "reference frame " + std::to_string(ref) +
                                                      " is outside the stack of " + std::to_string(n));
  result.reference_frame = ref;
  result.to_reference.assign(static_cast<std::size_t>(n), cv::Matx33d::eye());
  result.report.model["mode"] = params.mode;
  result.report.model["reference_frame"] = ref;

  if (params.mode == "off" || n == 1) {
    result.frames = std::move(frames);
    result.model = MotionModel::identity;
    result.report.model["motion_model"] = "identity";
    result.report.model["reason"] = n == 1 ? "one frame: nothing to register" : "stabilisation switched off";
    result.report.ms = timer.elapsed_ms();
    return result;
  }
  const std::optional<MotionModel> forced = forced_motion_model(params);

  int given = 0;
  TrackingStack stack = prepare_tracking(frames, params, prepared, given);
  result.report.metrics["prepare_ms"] = timer.elapsed_ms();  // the reduced frames, corners, pyramids
  result.report.metrics["frames_prepared_as_they_arrived"] = given;
  PairMotion pairs = track_and_fit_pairs(stack, params);
  stack.frames.clear();
  result.report.metrics["tracking_ms"] = timer.elapsed_ms();

  const MotionModel model = choose_stack_model(pairs, stack.corners, forced, params, result.report);
  result.model = model;
  const cv::Size frame_size = frames.front().size();
  screen_pair_transforms(pairs, model, frame_size, params, result.report);
  chain_neighbour_transforms(pairs, model, ref, result.to_reference);
  report_registered_motion(pairs, model, result.to_reference, frame_size, result.report);

  const double warp_start_ms = timer.elapsed_ms();
  // Frames left where they are keep their reductions for the index maps' first coarser level.
  if (model == MotionModel::identity && stack.down == 2) result.reduced = std::move(stack.reduced);
  stack.reduced.clear();
  if (model != MotionModel::identity) {
    result.report.model["interpolation"] = params.interpolation;
    warp_onto_reference(frames, result.to_reference, ref, model, params.interpolation);
  }
  result.frames = std::move(frames);
  result.report.ms = timer.elapsed_ms();
  result.report.metrics["warp_ms"] = result.report.ms - warp_start_ms;
  return result;
}

}  // namespace psfcam::pipeline::sweep
