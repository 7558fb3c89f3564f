#include "psfcam/pipeline/sweep/segment_fill.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <future>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/graph_segmentation.hpp"

namespace psfcam::pipeline::sweep {

Segmentation oversegment(const cv::Mat& all_in_focus, const SegmentationParams& params) {
  return OversegmentLater(all_in_focus, params, false).get();
}

OversegmentLater::OversegmentLater(const cv::Mat& all_in_focus, const SegmentationParams& params, bool beside)
    : params_(params), size_(all_in_focus.size()), beside_(beside) {
  StageTimer timer;
  if (params.downscale != 1 && params.downscale != 2 && params.downscale != 4)
    throw PipelineError("params.seg_downscale",
                        "seg_downscale must be 1, 2 or 4, got " + std::to_string(params.downscale));
  if (params.min_size_px < 1) throw PipelineError("params.seg_min_size", "seg_min_size must be ≥ 1 px");
  if (!(params.k > 0.0)) throw PipelineError("params.seg_k", "seg_k must be > 0");
  cv::Mat small = all_in_focus;
  for (int f = 1; f < params.downscale; f *= 2) cv::pyrDown(small, small);
  cv::Mat grey255;
  small.convertTo(grey255, CV_32F, 255.0);
  cv::Mat smooth = graph_segmentation_smoothing(grey255, params.sigma);
  const int min_size = std::max(1, params.min_size_px / (params.downscale * params.downscale));
  const auto k = static_cast<float>(params.k);
  graph_ = std::async(beside ? std::launch::async : std::launch::deferred, [smooth, k, min_size] {
    StageTimer graph_timer;
    Graph g;
    g.labels = graph_segmentation_of_smoothed(smooth, k, min_size, &g.count);
    g.ms = graph_timer.elapsed_ms();
    return g;
  });
  caller_ms_ = timer.elapsed_ms();
}

OversegmentLater::~OversegmentLater() {
  if (graph_.valid()) graph_.wait();
}

Segmentation OversegmentLater::get() {
  StageTimer timer;
  Graph g = graph_.get();
  Segmentation out;
  if (params_.downscale > 1)
    cv::resize(g.labels, out.labels, size_, 0, 0, cv::INTER_NEAREST);
  else
    out.labels = g.labels;
  out.count = g.count;
  out.report.name = "oversegment";
  out.report.model["method"] = "graph (Felzenszwalb-Huttenlocher)";
  out.report.model["sigma"] = params_.sigma;
  out.report.model["k"] = params_.k;
  out.report.model["min_size_px"] = params_.min_size_px;
  out.report.model["downscale"] = params_.downscale;
  out.report.metrics["segments"] = out.count;
  // ms: the caller's time in this stage (with the graph beside other work, the wait for it).
  out.report.metrics["graph_ms"] = g.ms;
  if (beside_) out.report.model["graph"] = "on a thread of its own, beside the stages before it";
  out.report.ms = caller_ms_ + timer.elapsed_ms();
  return out;
}

namespace {

// Least-squares plane d = a·x + b·y + c through one segment's reliable indices (coordinates are
// relative to the segment's first reliable pixel to keep the normal equations well conditioned).
struct PlaneSums {
  double n = 0, sx = 0, sy = 0, sd = 0, sxx = 0, sxy = 0, syy = 0, sxd = 0, syd = 0;
  void add(double x, double y, double d) {
    n += 1;
    sx += x;
    sy += y;
    sd += d;
    sxx += x * x;
    sxy += x * y;
    syy += y * y;
    sxd += x * d;
    syd += y * d;
  }
  // Returns (a, b, c); a constant when the points do not span a plane.
  std::array<double, 3> solve() const {
    const cv::Matx33d a(sxx, sxy, sx, sxy, syy, sy, sx, sy, n);
    const cv::Vec3d rhs(sxd, syd, sd);
    cv::Vec3d p;
    if (std::abs(cv::determinant(a)) > 1e-9 * std::max(1.0, n * n * n) && cv::solve(a, rhs, p, cv::DECOMP_LU))
      return {p[0], p[1], p[2]};
    return {0.0, 0.0, n > 0 ? sd / n : 0.0};
  }
};

// A segment keeps its plane only where this share of its reliable indices lie within one frame of
// it (and at least m do).
constexpr double kMinInlierShare = 0.8;

// Per segment: its plane d = a·x + b·y + c in coordinates relative to its first reliable pixel
// (`origin`), the range of its inlier indices the plane's values are clamped to, and whether the
// plane fills the segment's holes.
struct SegmentPlanes {
  std::vector<std::array<double, 3>> plane;
  std::vector<cv::Point> origin;
  std::vector<float> lo, hi;
  std::vector<unsigned char> use_plane;
  int plane_segments = 0;
};

// Pass 1: the sums of each segment's reliable indices, and its plane where it has at least m.
std::vector<PlaneSums> fit_all_reliable(const cv::Mat& reliable, const cv::Mat& labels, int m,
                                        SegmentPlanes& planes) {
  const auto count = planes.plane.size();
  std::vector<PlaneSums> sums(count);
  for (int y = 0; y < reliable.rows; ++y) {
    const float* d = reliable.ptr<float>(y);
    const int* l = labels.ptr<int>(y);
    for (int x = 0; x < reliable.cols; ++x) {
      if (std::isnan(d[x])) continue;
      auto& o = planes.origin[static_cast<std::size_t>(l[x])];
      if (o.x < 0) o = cv::Point(x, y);
      sums[static_cast<std::size_t>(l[x])].add(x - o.x, y - o.y, d[x]);
    }
  }
  for (std::size_t s = 0; s < count; ++s)
    if (sums[s].n >= m) planes.plane[s] = sums[s].solve();
  return sums;
}

// Pass 2: the refit on the indices within one frame of the first plane, so a few wrong indices do
// not tilt it. A segment whose reliable indices do not lie on one plane straddles a depth edge the
// image does not show: it is filled from the nearest reliable index instead of forcing a plane.
void refit_on_inliers(const cv::Mat& reliable, const cv::Mat& labels, int m,
                      const std::vector<PlaneSums>& sums, SegmentPlanes& planes) {
  const auto count = planes.plane.size();
  std::vector<PlaneSums> inlier_sums(count);
  for (int y = 0; y < reliable.rows; ++y) {
    const float* d = reliable.ptr<float>(y);
    const int* l = labels.ptr<int>(y);
    for (int x = 0; x < reliable.cols; ++x) {
      if (std::isnan(d[x])) continue;
      const auto s = static_cast<std::size_t>(l[x]);
      if (sums[s].n < m) continue;
      const double px = x - planes.origin[s].x, py = y - planes.origin[s].y;
      const double fit = planes.plane[s][0] * px + planes.plane[s][1] * py + planes.plane[s][2];
      if (std::abs(d[x] - fit) <= 1.0) {
        inlier_sums[s].add(px, py, d[x]);
        planes.lo[s] = std::min(planes.lo[s], d[x]);
        planes.hi[s] = std::max(planes.hi[s], d[x]);
      }
    }
  }
  for (std::size_t s = 0; s < count; ++s) {
    if (inlier_sums[s].n >= m && inlier_sums[s].n >= kMinInlierShare * sums[s].n) {
      planes.plane[s] = inlier_sums[s].solve();
      planes.use_plane[s] = 1;
      ++planes.plane_segments;
    }
  }
}

SegmentPlanes fit_segment_planes(const cv::Mat& reliable, const Segmentation& segmentation, int m) {
  const auto count = static_cast<std::size_t>(segmentation.count);
  SegmentPlanes planes;
  planes.plane.resize(count);
  planes.origin.assign(count, cv::Point(-1, -1));
  planes.lo.assign(count, std::numeric_limits<float>::infinity());
  planes.hi.assign(count, -std::numeric_limits<float>::infinity());
  planes.use_plane.assign(count, 0);
  const std::vector<PlaneSums> sums = fit_all_reliable(reliable, segmentation.labels, m, planes);
  refit_on_inliers(reliable, segmentation.labels, m, sums, planes);
  return planes;
}

// Sets every hole (NaN) of `out.index` and its fill kind: the segment's plane where it has one and
// agrees with the nearest reliable index within one frame, the nearest reliable index otherwise.
// With no reliable index at all every pixel is marked a nearest fill and the holes stay NaN.
void fill_holes(const cv::Mat& reliable, const cv::Mat& labels, const SegmentPlanes& planes,
                FillResult& out) {
  const int rows = reliable.rows, cols = reliable.cols;
  cv::Mat hole_mask(reliable.size(), CV_8U, cv::Scalar(0));
  std::vector<float> reliable_values;  // in row-major order: the labels distanceTransform assigns
  reliable_values.reserve(static_cast<std::size_t>(reliable.total()));
  for (int y = 0; y < rows; ++y) {
    const float* d = reliable.ptr<float>(y);
    unsigned char* h = hole_mask.ptr<unsigned char>(y);
    for (int x = 0; x < cols; ++x) {
      if (std::isnan(d[x]))
        h[x] = 255;
      else
        reliable_values.push_back(d[x]);
    }
  }
  if (reliable_values.empty()) {
    out.fill_kind.setTo(kFillNearest);
    return;
  }
  // Voronoi labels of the reliable pixels: the nearest reliable index of every hole.
  cv::Mat dist, nearest;
  cv::distanceTransform(hole_mask, dist, nearest, cv::DIST_L2, cv::DIST_MASK_5, cv::DIST_LABEL_PIXEL);
  for (int y = 0; y < rows; ++y) {
    const int* l = labels.ptr<int>(y);
    const int* nl = nearest.ptr<int>(y);
    const unsigned char* h = hole_mask.ptr<unsigned char>(y);
    float* o = out.index.ptr<float>(y);
    unsigned char* k = out.fill_kind.ptr<unsigned char>(y);
    for (int x = 0; x < cols; ++x) {
      if (!h[x]) continue;
      const float near_value = nl[x] >= 1 && static_cast<std::size_t>(nl[x]) <= reliable_values.size()
                                   ? reliable_values[static_cast<std::size_t>(nl[x] - 1)]
                                   : std::numeric_limits<float>::quiet_NaN();
      const auto s = static_cast<std::size_t>(l[x]);
      if (planes.use_plane[s]) {
        const auto& p = planes.plane[s];
        const double v = p[0] * (x - planes.origin[s].x) + p[1] * (y - planes.origin[s].y) + p[2];
        const float pv = std::clamp(static_cast<float>(v), planes.lo[s], planes.hi[s]);
        // The plane interpolates only where it agrees with the nearest reliable index: a hole
        // whose nearest evidence says another depth lies across an edge the segment missed.
        if (!(std::abs(pv - near_value) > 1.0f)) {
          o[x] = pv;
          k[x] = kFillPlane;
          continue;
        }
      }
      o[x] = near_value;
      k[x] = kFillNearest;
    }
  }
}

}  // namespace

FillResult fill_index_holes(const cv::Mat& reliable, const Segmentation& segmentation, int m) {
  StageTimer timer;
  if (m < 3)
    throw PipelineError("params.m", "m must be ≥ 3 (a plane needs three points), got " + std::to_string(m));
  if (segmentation.labels.size() != reliable.size())
    throw PipelineError("labels", "segmentation and index map differ in size");
  const int count = segmentation.count;

  const SegmentPlanes planes = fit_segment_planes(reliable, segmentation, m);
  FillResult out;
  out.index = reliable.clone();
  out.fill_kind = cv::Mat(reliable.size(), CV_8U, cv::Scalar(kFillReliable));
  fill_holes(reliable, segmentation.labels, planes, out);

  const double total = static_cast<double>(reliable.total());
  out.report.name = "fill";
  out.report.model["m"] = m;
  out.report.model["rule"] =
      "plane fit (refit on inliers within 1 frame) where a segment has ≥ m reliable "
      "indices, ≥ 80 % of them fit the plane and the plane agrees with the nearest "
      "reliable index within 1 frame; nearest reliable index otherwise";
  out.report.metrics["segments_plane"] = planes.plane_segments;
  out.report.metrics["segments_nearest"] = count - planes.plane_segments;
  out.report.metrics["plane_filled_fraction"] = cv::countNonZero(out.fill_kind == kFillPlane) / total;
  out.report.metrics["nearest_filled_fraction"] = cv::countNonZero(out.fill_kind == kFillNearest) / total;
  out.report.ms = timer.elapsed_ms();
  return out;
}

}  // namespace psfcam::pipeline::sweep
