#include "psfcam/pipeline/sweep/graph_segmentation.hpp"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <vector>

namespace psfcam::pipeline::sweep {
namespace {

// An edge as 8 bytes: its weight and (pixel index << 2 | direction), direction 0..3 = the
// neighbour above, to the left, below, to the right.
struct Edge {
  float w;
  std::uint32_t code;
};

// Union-find over pixels: union by size, path halving. Only the partition matters (thresholds are
// kept per root), so the choice of root does not change the segmentation.
struct Components {
  std::vector<int> parent, size;
  std::vector<float> threshold;
  Components(int n, float k)
      : parent(static_cast<std::size_t>(n)),
        size(static_cast<std::size_t>(n), 1),
        threshold(static_cast<std::size_t>(n), k) {
    for (int i = 0; i < n; ++i) parent[static_cast<std::size_t>(i)] = i;
  }
  int find(int p) {
    while (parent[static_cast<std::size_t>(p)] != p) {
      const int up = parent[static_cast<std::size_t>(parent[static_cast<std::size_t>(p)])];
      parent[static_cast<std::size_t>(p)] = up;
      p = up;
    }
    return p;
  }
  // Joins two roots; returns the new root.
  int join(int a, int b) {
    if (size[static_cast<std::size_t>(a)] < size[static_cast<std::size_t>(b)]) std::swap(a, b);
    parent[static_cast<std::size_t>(b)] = a;
    size[static_cast<std::size_t>(a)] += size[static_cast<std::size_t>(b)];
    return a;
  }
};

}  // namespace

cv::Mat graph_segmentation(const cv::Mat& image, double sigma, float k, int min_size, int* count) {
  if (image.empty()) throw std::invalid_argument("graph_segmentation: empty image");
  const int rows = image.rows, cols = image.cols, channels = image.channels();
  const std::uint64_t n = static_cast<std::uint64_t>(rows) * static_cast<std::uint64_t>(cols);
  if (n > (std::numeric_limits<std::uint32_t>::max() >> 2))
    throw std::invalid_argument("graph_segmentation: image too large (at most 2^30 pixels)");
  cv::Mat f, smooth;
  image.convertTo(f, CV_32F);
  cv::GaussianBlur(f, smooth, cv::Size(0, 0), sigma > 0 ? sigma : 0.001, sigma > 0 ? sigma : 0.001);

  // Edges in ximgproc's order: pixels in raster order, each with its neighbours above, left, below,
  // right (those inside the image). The squared distance is summed channel by channel in float,
  // each square formed in double, as ximgproc sums std::pow(difference, 2).
  static const int kDy[4] = {-1, 0, 1, 0}, kDx[4] = {0, -1, 0, 1};
  std::vector<Edge> edges;
  edges.reserve(static_cast<std::size_t>(4 * n));
  for (int y = 0; y < rows; ++y) {
    const float* p = smooth.ptr<float>(y);
    for (int x = 0; x < cols; ++x) {
      const std::uint32_t from =
          static_cast<std::uint32_t>(y) * static_cast<std::uint32_t>(cols) + static_cast<std::uint32_t>(x);
      for (int d = 0; d < 4; ++d) {
        const int y2 = y + kDy[d], x2 = x + kDx[d];
        if (y2 < 0 || y2 >= rows || x2 < 0 || x2 >= cols) continue;
        const float* q = smooth.ptr<float>(y2);
        float total = 0.0f;
        for (int c = 0; c < channels; ++c) {
          const float diff = p[x * channels + c] - q[x2 * channels + c];
          total = static_cast<float>(static_cast<double>(total) + static_cast<double>(diff) * diff);
        }
        edges.push_back({std::sqrt(total), from << 2 | static_cast<std::uint32_t>(d)});
      }
    }
  }
  // Not stable: equal weights end up in the order std::sort leaves them in, which is the order
  // ximgproc meets them in because it sorts the same sequence with the same comparison.
  std::sort(edges.begin(), edges.end(), [](const Edge& a, const Edge& b) { return a.w < b.w; });

  const auto to_pixel = [cols](std::uint32_t code) {
    const int from = static_cast<int>(code >> 2);
    const int d = static_cast<int>(code & 3u);
    return from + kDy[d] * cols + kDx[d];
  };
  Components cs(static_cast<int>(n), k);
  for (Edge& e : edges) {
    const int a = cs.find(static_cast<int>(e.code >> 2)), b = cs.find(to_pixel(e.code));
    if (a == b) continue;
    if (e.w <= cs.threshold[static_cast<std::size_t>(a)] &&
        e.w <= cs.threshold[static_cast<std::size_t>(b)]) {
      const int r = cs.join(a, b);
      cs.threshold[static_cast<std::size_t>(r)] =
          e.w + k / static_cast<float>(cs.size[static_cast<std::size_t>(r)]);
      e.w = 0.0f;  // merged: the small-segment pass skips it (as it skips edges of weight 0)
    }
  }
  for (const Edge& e : edges) {
    if (!(e.w > 0.0f)) continue;
    const int a = cs.find(static_cast<int>(e.code >> 2)), b = cs.find(to_pixel(e.code));
    if (a != b &&
        (cs.size[static_cast<std::size_t>(a)] < min_size || cs.size[static_cast<std::size_t>(b)] < min_size))
      cs.join(a, b);
  }

  cv::Mat labels(rows, cols, CV_32S);
  std::vector<int> id(static_cast<std::size_t>(n), -1);
  int next = 0;
  for (int y = 0; y < rows; ++y) {
    int* l = labels.ptr<int>(y);
    for (int x = 0; x < cols; ++x) {
      int& slot = id[static_cast<std::size_t>(cs.find(y * cols + x))];
      if (slot < 0) slot = next++;
      l[x] = slot;
    }
  }
  if (count) *count = next;
  return labels;
}

}  // namespace psfcam::pipeline::sweep
