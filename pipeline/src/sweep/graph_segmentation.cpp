#include "psfcam/pipeline/sweep/graph_segmentation.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <utility>
#include <vector>

namespace psfcam::pipeline::sweep {
namespace {

// An edge as 8 bytes: its weight and (pixel index << 2 | direction), direction 0..3 = the
// neighbour above, to the left, below, to the right.
struct Edge {
  float w;
  std::uint32_t code;
};
static_assert(sizeof(Edge) == 8, "an edge fills one CV_32FC2 element");

// n elements of T in a cv::Mat's buffer rather than the heap: under the pipelines' allocator
// (keep_freed_buffers) the freed block returns to its pool, which serves the next large Mat from
// it or unmaps it; the heap would keep the freed megabytes beside the pool for good (on the
// sweep's edges, the sort's second buffer raised the run's peak by 7 MB; run on a thread of its
// own, the union-find's arrays went to a heap arena of that thread's and raised it by 6 MB).
template <typename T>
class PooledArray {
 public:
  explicit PooledArray(std::size_t n)
      : storage_(static_cast<int>(std::max<std::size_t>(1, (n + kRow - 1) / kRow)), kRow,
                 CV_8UC(static_cast<int>(sizeof(T)))),
        data_(reinterpret_cast<T*>(storage_.data)) {}
  T& operator[](std::size_t i) { return data_[i]; }
  const T& operator[](std::size_t i) const { return data_[i]; }
  T* data() { return data_; }
  const T* data() const { return data_; }
  void swap(PooledArray& other) noexcept {
    std::swap(storage_, other.storage_);
    std::swap(data_, other.data_);
  }

 private:
  static constexpr int kRow = 4096;
  cv::Mat storage_;
  T* data_;
};

class EdgeList {
 public:
  explicit EdgeList(std::size_t capacity, std::size_t size = 0) : edges_(capacity), size_(size) {}
  void push_back(const Edge& e) { edges_[size_++] = e; }
  Edge& operator[](std::size_t i) { return edges_[i]; }
  Edge* begin() { return edges_.data(); }
  Edge* end() { return edges_.data() + size_; }
  const Edge* begin() const { return edges_.data(); }
  const Edge* end() const { return edges_.data() + size_; }
  std::size_t size() const { return size_; }
  void swap(EdgeList& other) noexcept {
    edges_.swap(other.edges_);
    std::swap(size_, other.size_);
  }

 private:
  PooledArray<Edge> edges_;
  std::size_t size_;
};

// Union-find over pixels: union by size, path halving. Only the partition matters (thresholds are
// kept per root), so the choice of root does not change the segmentation.
struct Components {
  PooledArray<int> parent, size;
  PooledArray<float> threshold;
  Components(int n, float k)
      : parent(static_cast<std::size_t>(n)),
        size(static_cast<std::size_t>(n)),
        threshold(static_cast<std::size_t>(n)) {
    for (int i = 0; i < n; ++i) {
      const auto u = static_cast<std::size_t>(i);
      parent[u] = i;
      size[u] = 1;
      threshold[u] = k;
    }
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

// The edges in increasing weight, equal weights in the order they are listed: a stable radix sort
// on the weights' bit patterns (a non-negative float orders as its bits; a NaN weight, from a NaN
// pixel, goes last and never merges), one byte per pass, a pass skipped where every edge has the
// same byte. About a tenth of std::sort's time on the sweep's 1.3 M edges.
void sort_by_weight(EdgeList& edges) {
  constexpr int kPasses = 4;
  const auto key = [](const Edge& e) {
    std::uint32_t k;
    std::memcpy(&k, &e.w, sizeof k);
    return k;
  };
  std::array<std::array<std::size_t, 256>, kPasses> count{};
  for (const Edge& e : edges) {
    const std::uint32_t k = key(e);
    for (int p = 0; p < kPasses; ++p) ++count[static_cast<std::size_t>(p)][(k >> (8 * p)) & 255u];
  }
  EdgeList spare(edges.size(), edges.size());
  EdgeList *from = &edges, *to = &spare;
  for (int p = 0; p < kPasses; ++p) {
    std::array<std::size_t, 256>& c = count[static_cast<std::size_t>(p)];
    if (std::find(c.begin(), c.end(), edges.size()) != c.end()) continue;  // one byte value throughout
    std::size_t next = 0;
    for (std::size_t& bucket : c) next += std::exchange(bucket, next);  // bucket → its first slot
    for (const Edge& e : *from) (*to)[c[(key(e) >> (8 * p)) & 255u]++] = e;
    std::swap(from, to);
  }
  if (from != &edges) edges.swap(spare);
}

}  // namespace

cv::Mat graph_segmentation(const cv::Mat& image, double sigma, float k, int min_size, int* count) {
  return graph_segmentation_of_smoothed(graph_segmentation_smoothing(image, sigma), k, min_size, count);
}

cv::Mat graph_segmentation_smoothing(const cv::Mat& image, double sigma) {
  if (image.empty()) throw std::invalid_argument("graph_segmentation: empty image");
  const std::uint64_t n = static_cast<std::uint64_t>(image.rows) * static_cast<std::uint64_t>(image.cols);
  if (n > (std::numeric_limits<std::uint32_t>::max() >> 2))
    throw std::invalid_argument("graph_segmentation: image too large (at most 2^30 pixels)");
  cv::Mat f, smooth;
  image.convertTo(f, CV_32F);
  cv::GaussianBlur(f, smooth, cv::Size(0, 0), sigma > 0 ? sigma : 0.001, sigma > 0 ? sigma : 0.001);
  return smooth;
}

cv::Mat graph_segmentation_of_smoothed(const cv::Mat& smooth, float k, int min_size, int* count) {
  if (smooth.empty() || smooth.depth() != CV_32F)
    throw std::invalid_argument("graph_segmentation: the smoothed image must be float");
  const int rows = smooth.rows, cols = smooth.cols, channels = smooth.channels();
  const std::uint64_t n = static_cast<std::uint64_t>(rows) * static_cast<std::uint64_t>(cols);
  if (n > (std::numeric_limits<std::uint32_t>::max() >> 2))
    throw std::invalid_argument("graph_segmentation: image too large (at most 2^30 pixels)");

  // ximgproc lists each pixel's neighbours above, left, below and right, pixels in raster order,
  // so every pair twice with one weight (the difference's sign does not change its square). In the
  // stable order the pair's listing from its upper or left pixel comes first, and its second
  // listing can never merge: either the first merged the pair, or a component's threshold was
  // below the weight, and a threshold changes only when its component merges, which that same test
  // forbids among equal weights; in the small-segment pass sizes only grow. So each pair is listed
  // once, from that pixel (below, then right): the same labels, half the edges to sort and walk.
  // The squared distance is summed channel by channel in float, each square formed in double, as
  // ximgproc sums std::pow(difference, 2).
  static const int kDy[4] = {-1, 0, 1, 0}, kDx[4] = {0, -1, 0, 1};
  EdgeList edges(static_cast<std::size_t>(2 * n));
  for (int y = 0; y < rows; ++y) {
    const float* p = smooth.ptr<float>(y);
    for (int x = 0; x < cols; ++x) {
      const std::uint32_t from =
          static_cast<std::uint32_t>(y) * static_cast<std::uint32_t>(cols) + static_cast<std::uint32_t>(x);
      for (int d = 2; d < 4; ++d) {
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
  sort_by_weight(edges);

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
  PooledArray<int> id(static_cast<std::size_t>(n));
  std::fill_n(id.data(), n, -1);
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
