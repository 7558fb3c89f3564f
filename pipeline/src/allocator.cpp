#include "psfcam/pipeline/allocator.hpp"

#include <sys/mman.h>
#include <unistd.h>

#include <cstdint>
#include <cstdlib>  // defines __GLIBC__ where glibc is the C library
#include <mutex>
#include <new>
#include <opencv2/core.hpp>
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

constexpr std::size_t kUnit = std::size_t(2) << 20;  // one transparent huge page
// The kernel's page size: 4 KB on x86-64, 4, 16 or 64 KB on arm64 (the Raspberry Pi 5's kernel uses
// 16 KB). Blocks are whole pages of it, so every munmap below starts and ends on a page boundary.
std::size_t page_bytes() {
  static const std::size_t page = [] {
    const long n = ::sysconf(_SC_PAGESIZE);
    return n > 0 ? static_cast<std::size_t>(n) : std::size_t(4096);
  }();
  return page;
}

constexpr std::size_t kPooledFrom = std::size_t(1) << 20;  // 1280×1024 8-bit masks and up

// The mapped size of a block for `bytes`: whole 2 MB units and the rest in the kernel's pages. A
// rest rounded up to one more huge page would be resident whole: a 1280×1024 float frame (5.2 MB)
// would hold 6 MB and a 640×512 one (1.3 MB) 2 MB, which put `psfcam process sweep`'s peak on 20
// such frames at 310 MB instead of 258 MB. Faulting the rest in 4 KB pages costs 0.5–0.7 ms per MB
// on the 2-core VM (a huge page 0.06 ms per MB once the host backs it, 3 ms per MB before), and
// only when a block is first mapped: the pool serves the next Mat of the size from it.
std::size_t block_bytes(std::size_t bytes) {
  const std::size_t page = page_bytes();
  const std::size_t whole = bytes / kUnit * kUnit, rest = bytes - whole;
  return whole + (rest + page - 1) / page * page;
}

// 2 MB-aligned anonymous memory of `bytes` (block_bytes()), its whole 2 MB units advised as huge
// pages; nullptr when the kernel refuses the mapping.
void* map_block(std::size_t bytes) {
  void* p = ::mmap(nullptr, bytes + kUnit, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (p == MAP_FAILED) return nullptr;
  const auto base = reinterpret_cast<std::uintptr_t>(p);
  const std::uintptr_t aligned = (base + kUnit - 1) & ~(kUnit - 1);
  if (aligned > base) ::munmap(p, aligned - base);
  if (const std::size_t tail = base + bytes + kUnit - (aligned + bytes); tail > 0)
    ::munmap(reinterpret_cast<void*>(aligned + bytes), tail);
  if (const std::size_t huge = bytes / kUnit * kUnit; huge > 0)
    ::madvise(reinterpret_cast<void*>(aligned), huge, MADV_HUGEPAGE);  // advice only
  return reinterpret_cast<void*>(aligned);
}

class ImageBufferAllocator final : public cv::MatAllocator {
  struct Block {
    void* p;
    std::size_t pages;  // pages mapped (page_bytes() each)
  };

 public:
  cv::UMatData* allocate(int dims, const int* sizes, int type, void* data, std::size_t* step, cv::AccessFlag,
                         cv::UMatUsageFlags) const override {
    // the layout rules of OpenCV's standard allocator
    std::size_t total = CV_ELEM_SIZE(type);
    for (int i = dims - 1; i >= 0; --i) {
      if (step) {
        if (data && step[i] != cv::Mat::AUTO_STEP) {
          CV_Assert(total <= step[i]);
          total = step[i];
        } else {
          step[i] = total;
        }
      }
      total *= sizes[i];
    }
    auto* u = new cv::UMatData(this);
    u->size = total;
    if (data) {
      u->data = u->origdata = static_cast<uchar*>(data);
      u->flags |= cv::UMatData::USER_ALLOCATED;
    } else if (total >= kPooledFrom) {
      Block block{};
      try {
        block = take(block_bytes(total) / page_bytes());
      } catch (...) {
        delete u;
        throw;
      }
      u->data = u->origdata = static_cast<uchar*>(block.p);
      u->allocatorFlags_ = static_cast<int>(block.pages);  // > 0: a pooled block of that many pages
    } else {
      u->data = u->origdata = static_cast<uchar*>(cv::fastMalloc(total));
    }
    return u;
  }

  bool allocate(cv::UMatData* u, cv::AccessFlag, cv::UMatUsageFlags) const override { return u != nullptr; }

  void deallocate(cv::UMatData* u) const override {
    if (!u) return;
    CV_Assert(u->urefcount == 0 && u->refcount == 0);
    if (!(u->flags & cv::UMatData::USER_ALLOCATED)) {
      if (u->allocatorFlags_ > 0)
        give_back(u->origdata, static_cast<std::size_t>(u->allocatorFlags_));
      else
        cv::fastFree(u->origdata);
    }
    delete u;
  }

  void release() const {
    std::vector<Block> gone;
    {
      std::lock_guard lk(m_);
      gone.swap(pool_);
      stats_.pooled_bytes = 0;
    }
    for (const Block& b : gone) ::munmap(b.p, b.pages * page_bytes());
  }

  ImageBufferPoolStats stats() const {
    std::lock_guard lk(m_);
    return stats_;
  }

 private:
  // A pooled block of exactly `pages` (the newest), or a new mapping after unmapping at least as
  // much pooled memory, oldest first.
  Block take(std::size_t pages) const {
    std::vector<Block> evicted;
    {
      std::lock_guard lk(m_);
      for (std::size_t i = pool_.size(); i-- > 0;) {
        if (pool_[i].pages != pages) continue;
        const Block b = pool_[i];
        pool_.erase(pool_.begin() + static_cast<std::ptrdiff_t>(i));
        stats_.pooled_bytes -= pages * page_bytes();
        stats_.live_bytes += pages * page_bytes();
        ++stats_.reused;
        return b;
      }
      std::size_t freed = 0, n = 0;
      for (; n < pool_.size() && freed < pages; ++n) freed += pool_[n].pages;
      evicted.assign(pool_.begin(), pool_.begin() + static_cast<std::ptrdiff_t>(n));
      pool_.erase(pool_.begin(), pool_.begin() + static_cast<std::ptrdiff_t>(n));
      stats_.pooled_bytes -= freed * page_bytes();
      stats_.live_bytes += pages * page_bytes();
      ++stats_.mapped;
    }
    for (const Block& b : evicted) ::munmap(b.p, b.pages * page_bytes());
    void* p = map_block(pages * page_bytes());
    if (!p) {
      std::lock_guard lk(m_);
      stats_.live_bytes -= pages * page_bytes();
      throw std::bad_alloc();
    }
    return {p, pages};
  }

  void give_back(void* p, std::size_t pages) const {
    std::lock_guard lk(m_);
    pool_.push_back({p, pages});
    stats_.live_bytes -= pages * page_bytes();
    stats_.pooled_bytes += pages * page_bytes();
  }

  mutable std::mutex m_;
  mutable std::vector<Block> pool_;  // in the order the blocks were freed
  mutable ImageBufferPoolStats stats_;
};

ImageBufferAllocator& instance() {
  static auto* allocator = new ImageBufferAllocator;  // never destroyed: Mats may outlive statics
  return *allocator;
}

}  // namespace

cv::MatAllocator* image_buffer_allocator() { return &instance(); }

ImageBufferPoolStats image_buffer_pool_stats() { return instance().stats(); }

void keep_freed_buffers() {
#if defined(__GLIBC__)
  // Blocks up to 32 MB (glibc's largest mmap threshold) come from the heap, and up to 1 GB of free
  // heap top is kept rather than trimmed.
  mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024);
  mallopt(M_TRIM_THRESHOLD, 1024 * 1024 * 1024);
#endif
  if (!kSanitizedHeap) cv::Mat::setDefaultAllocator(image_buffer_allocator());
}

void use_one_heap_arena() {
#if defined(__GLIBC__)
  mallopt(M_ARENA_MAX, 1);
#endif
}

void release_freed_buffers() {
  instance().release();
#if defined(__GLIBC__)
  malloc_trim(0);
#endif
}

}  // namespace psfcam::pipeline
