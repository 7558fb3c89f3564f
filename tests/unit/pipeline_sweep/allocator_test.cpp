#include "psfcam/pipeline/allocator.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <opencv2/core.hpp>
#include <utility>
#include <vector>

#if defined(__GLIBC__)
#include <malloc.h>
#endif

namespace psfcam::pipeline {
namespace {

#if defined(__SANITIZE_ADDRESS__)
constexpr bool kSanitizedHeap = true;
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
constexpr bool kSanitizedHeap = true;
#else
constexpr bool kSanitizedHeap = false;
#endif
#else
constexpr bool kSanitizedHeap = false;
#endif

constexpr std::size_t kHugePage = std::size_t(2) << 20;

std::size_t page() { return static_cast<std::size_t>(::sysconf(_SC_PAGESIZE)); }
std::size_t whole_pages(std::size_t bytes) { return (bytes + page() - 1) / page() * page(); }

// A Mat from the pool (whatever the process default is).
cv::Mat pooled(int rows, int cols, int type) {
  cv::Mat m;
  m.allocator = image_buffer_allocator();
  m.create(rows, cols, type);
  return m;
}

TEST(Allocator, AFreedFrameSizedBufferStaysInTheHeapUntilReleased) {
#if !defined(__GLIBC__)
  GTEST_SKIP() << "glibc only";
#else
  if (kSanitizedHeap) GTEST_SKIP() << "the sanitizer replaces the allocator";
  keep_freed_buffers();
  // 24 MB: above anything glibc's dynamic threshold would have reached from this binary's frames,
  // so with the defaults it is mapped on its own and unmapped on free.
  constexpr std::size_t kBytes = 24u << 20;
  char* p = static_cast<char*>(std::malloc(kBytes));
  ASSERT_NE(p, nullptr);
  std::memset(p, 1, kBytes);
  std::free(p);
  EXPECT_GE(mallinfo2().fordblks, kBytes);  // kept as free heap, not returned
  release_freed_buffers();
  EXPECT_LT(mallinfo2().keepcost, kBytes);  // the main arena's free top went back to the kernel
#endif
}

TEST(Allocator, KeepFreedBuffersMakesThePoolOpenCvsDefault) {
  if (kSanitizedHeap) GTEST_SKIP() << "under the sanitizer OpenCV keeps its own allocator";
  keep_freed_buffers();
  EXPECT_EQ(cv::Mat::getDefaultAllocator(), image_buffer_allocator());
}

TEST(Allocator, AFreedImageBufferServesTheNextMatOfTheSameSize) {
  release_freed_buffers();
  const ImageBufferPoolStats before = image_buffer_pool_stats();
  const void* first = nullptr;
  {
    cv::Mat a = pooled(1024, 1280, CV_32F);
    first = a.data;
    a.setTo(1.0f);
  }
  EXPECT_GE(image_buffer_pool_stats().pooled_bytes, std::size_t(1280 * 1024 * 4));
  cv::Mat b = pooled(1024, 1280, CV_32F);
  EXPECT_EQ(static_cast<const void*>(b.data), first);
  const ImageBufferPoolStats after = image_buffer_pool_stats();
  EXPECT_EQ(after.reused, before.reused + 1);
  EXPECT_EQ(after.mapped, before.mapped + 1);
}

TEST(Allocator, ImageBuffersStartOnAHugePageBoundary) {
  cv::Mat a = pooled(1024, 1280, CV_32F), b = pooled(512, 1280, CV_16U);
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(a.data) % kHugePage, 0u);
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(b.data) % kHugePage, 0u);
}

TEST(Allocator, MatsUnderAMegabyteComeFromOpenCvsOwnAllocator) {
  const ImageBufferPoolStats before = image_buffer_pool_stats();
  cv::Mat small = pooled(256, 320, CV_32F);  // 320 KB
  small.setTo(2.0f);
  const ImageBufferPoolStats after = image_buffer_pool_stats();
  EXPECT_EQ(after.mapped, before.mapped);
  EXPECT_EQ(after.reused, before.reused);
  EXPECT_EQ(after.live_bytes, before.live_bytes);
}

TEST(Allocator, APoolMissUnmapsAtLeastAsMuchPooledMemoryAsItMaps) {
  release_freed_buffers();
  {  // 4 × 5.2 MB pooled: more than the 16 MB asked for below
    cv::Mat a = pooled(1024, 1280, CV_32F), b = pooled(1024, 1280, CV_32F), c = pooled(1024, 1280, CV_32F),
            d = pooled(1024, 1280, CV_32F);
  }
  const ImageBufferPoolStats before = image_buffer_pool_stats();
  ASSERT_GT(before.pooled_bytes, 0u);
  cv::Mat other = pooled(2048, 2048, CV_32F);  // 16 MB: no pooled block of its size
  const ImageBufferPoolStats after = image_buffer_pool_stats();
  EXPECT_EQ(after.mapped, before.mapped + 1);
  EXPECT_LE(after.live_bytes + after.pooled_bytes, before.live_bytes + before.pooled_bytes);
}

#if defined(__linux__)
// A pool miss takes the pooled blocks' pages over (moved, not copied or zeroed): the new block
// holds what they held, the whole of it is writable, and the process holds no more memory than
// before the request.
TEST(Allocator, APoolMissMovesPooledPagesIntoItsBlock) {
  release_freed_buffers();
  {  // 4 × 5.2 MB pooled, each with its own value
    cv::Mat a = pooled(1024, 1280, CV_32F), b = pooled(1024, 1280, CV_32F), c = pooled(1024, 1280, CV_32F),
            d = pooled(1024, 1280, CV_32F);
    a.setTo(1.0f);
    b.setTo(2.0f);
    c.setTo(3.0f);
    d.setTo(4.0f);
  }
  const ImageBufferPoolStats before = image_buffer_pool_stats();
  cv::Mat other = pooled(2048, 2048, CV_32F);  // 16 MB: three of the blocks and a fifth of the fourth
  const ImageBufferPoolStats after = image_buffer_pool_stats();
  EXPECT_EQ(after.mapped, before.mapped + 1);
  EXPECT_LE(after.live_bytes + after.pooled_bytes, before.live_bytes + before.pooled_bytes);
  EXPECT_EQ(after.moved_bytes - before.moved_bytes, 16u << 20);
  EXPECT_EQ(after.failed_moves, before.failed_moves);
  // The blocks were freed d, c, b, a (in reverse order of their declaration), and the oldest go
  // first: d's pages, then c's (each block is 5 MB, whole pages).
  const float* v = other.ptr<float>();
  EXPECT_EQ(v[0], 4.0f);
  EXPECT_EQ(v[1280 * 1024 + 5], 3.0f);
  // What a did not give stays pooled: 4 × 5 MB less the 16 MB taken.
  EXPECT_EQ(after.pooled_bytes, before.pooled_bytes - (16u << 20));
  other.setTo(9.0f);
  EXPECT_EQ(cv::countNonZero(other != 9.0f), 0);
}

// Blocks assembled from pieces of others, freed, reused and cut again never overlap a live block:
// random sizes, each live Mat filled with its own value and checked before it is freed.
TEST(Allocator, AssembledBlocksNeverOverlap) {
  release_freed_buffers();
  const ImageBufferPoolStats before = image_buffer_pool_stats();
  cv::RNG rng(5);
  std::vector<std::pair<cv::Mat, int>> live;
  for (int step = 0; step < 400; ++step) {
    if (live.size() > 6 || (!live.empty() && rng.uniform(0, 3) == 0)) {
      const std::size_t i = static_cast<std::size_t>(rng.uniform(0, static_cast<int>(live.size())));
      const auto& [m, value] = live[i];
      ASSERT_EQ(cv::countNonZero(m != value), 0) << "step " << step;
      live.erase(live.begin() + static_cast<std::ptrdiff_t>(i));
      continue;
    }
    const int rows = rng.uniform(256, 2048), cols = rng.uniform(1024, 2048);
    cv::Mat m = pooled(rows, cols, CV_8U);
    const int value = 1 + step % 250;
    m.setTo(value);
    live.emplace_back(m, value);
  }
  for (const auto& [m, value] : live) EXPECT_EQ(cv::countNonZero(m != value), 0);
  // Moves happened (most requests are a new size), and every one the pool tried succeeded: its
  // bookkeeping of the blocks' mappings matches the kernel's.
  const ImageBufferPoolStats after = image_buffer_pool_stats();
  EXPECT_GT(after.moved_bytes, before.moved_bytes);
  EXPECT_EQ(after.failed_moves, before.failed_moves);
  live.clear();
  release_freed_buffers();
  EXPECT_EQ(image_buffer_pool_stats().pooled_bytes, 0u);
}
#endif

TEST(Allocator, ReleaseReturnsEveryPooledBufferAndKeepsLiveOnes) {
  cv::Mat live = pooled(1024, 1280, CV_32F);
  live.setTo(3.0f);
  { cv::Mat gone = pooled(1024, 1280, CV_8U); }
  ASSERT_GT(image_buffer_pool_stats().pooled_bytes, 0u);
  release_freed_buffers();
  const ImageBufferPoolStats s = image_buffer_pool_stats();
  EXPECT_EQ(s.pooled_bytes, 0u);
  EXPECT_GE(s.live_bytes, live.total() * live.elemSize());
  EXPECT_EQ(cv::countNonZero(live != 3.0f), 0);
}

TEST(Allocator, AFrameMapsWholeHugePagesAndItsRestInPages) {
  // 5 MB (1280×1024 float): two huge pages and its 1.2 MB rest in the kernel's pages (4 KB here;
  // 16 or 64 KB on some arm64 kernels), not a third huge page that would be resident whole; a
  // 640×512 float frame (1.3 MB) is pages only.
  release_freed_buffers();
  const std::size_t base = image_buffer_pool_stats().live_bytes;
  {
    cv::Mat frame = pooled(1024, 1280, CV_32F);
    EXPECT_EQ(image_buffer_pool_stats().live_bytes - base,
              2 * kHugePage + whole_pages(1280 * 1024 * 4 - 2 * kHugePage));
  }
  {
    cv::Mat half = pooled(512, 640, CV_32F);
    EXPECT_EQ(image_buffer_pool_stats().live_bytes - base, whole_pages(640 * 512 * 4));
  }
  cv::Mat wider = pooled(1024, 1560, CV_32F);  // 6 389 760 bytes
  EXPECT_EQ(image_buffer_pool_stats().live_bytes - base,
            3 * kHugePage + whole_pages(6389760 - 3 * kHugePage));
}

TEST(Allocator, EveryBlockIsWholePagesOfTheKernelsPageSize) {
  // The pool unmaps the tail of each 2 MB-aligned mapping at the block's end, which the kernel
  // accepts only on a page boundary: with a fixed 4 KB page, a 16 KB-page kernel would refuse and
  // keep the tail mapped.
  release_freed_buffers();
  const std::size_t base = image_buffer_pool_stats().live_bytes;
  for (const int cols : {1283, 1601, 2047}) {
    cv::Mat odd = pooled(1031, cols, CV_8UC1);
    const std::size_t mapped = image_buffer_pool_stats().live_bytes - base;
    EXPECT_EQ(mapped % page(), 0u) << cols;
    EXPECT_GE(mapped, odd.total() * odd.elemSize()) << cols;
    odd.setTo(7);  // the whole buffer is writable
    EXPECT_EQ(odd.at<uchar>(odd.rows - 1, odd.cols - 1), 7) << cols;
  }
}

}  // namespace
}  // namespace psfcam::pipeline
