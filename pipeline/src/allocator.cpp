#include "psfcam/pipeline/allocator.hpp"

#include <sys/mman.h>
#include <unistd.h>

#include <cstdint>
#include <cstdlib>  // defines __GLIBC__ where glibc is the C library
#include <mutex>
#include <new>
#include <opencv2/core.hpp>
#include <optional>
#include <unordered_map>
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
// An assembled block is made of at most this many mappings (each one more to move next time, and
// one more of the kernel's mapping entries).
constexpr std::size_t kMaxRuns = 32;
#if defined(__linux__)
constexpr bool kCanMove = true;  // mremap
#else
constexpr bool kCanMove = false;
#endif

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
    std::size_t pages;              // pages mapped (page_bytes() each)
    std::vector<std::size_t> runs;  // its successive mappings in pages: {pages} unless assembled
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
  // A pooled block of exactly `pages` (the newest), or a block assembled from the pooled blocks
  // of other sizes, oldest first: their pages are moved into a new mapping (mremap, no copy and
  // no zeroing), the rest of the last one stays pooled, and only what the pool lacked is faulted
  // in afresh. So a request grows the process by no more than that lack.
  Block take(std::size_t pages) const {
    std::vector<Block> sources;
    {
      std::lock_guard lk(m_);
      for (std::size_t i = pool_.size(); i-- > 0;) {
        if (pool_[i].pages != pages) continue;
        Block b = std::move(pool_[i]);
        pool_.erase(pool_.begin() + static_cast<std::ptrdiff_t>(i));
        stats_.pooled_bytes -= pages * page_bytes();
        stats_.live_bytes += pages * page_bytes();
        ++stats_.reused;
        note_runs(b);
        return b;
      }
      std::size_t got = 0, n = 0;
      for (; n < pool_.size() && got < pages; ++n) got += pool_[n].pages;
      sources.assign(std::make_move_iterator(pool_.begin()),
                     std::make_move_iterator(pool_.begin() + static_cast<std::ptrdiff_t>(n)));
      pool_.erase(pool_.begin(), pool_.begin() + static_cast<std::ptrdiff_t>(n));
      stats_.pooled_bytes -= got * page_bytes();
      stats_.live_bytes += pages * page_bytes();
      ++stats_.mapped;
    }
    void* p = map_block(pages * page_bytes());
    if (!p) {
      for (const Block& b : sources) ::munmap(b.p, b.pages * page_bytes());
      std::lock_guard lk(m_);
      stats_.live_bytes -= pages * page_bytes();
      throw std::bad_alloc();
    }
    Block out{p, pages, {}};
    Moved moved = move_pages_into(out, sources);
    std::lock_guard lk(m_);
    stats_.moved_bytes += moved.pages * page_bytes();
    stats_.failed_moves += moved.failures;
    if (moved.rest) {
      stats_.pooled_bytes += moved.rest->pages * page_bytes();
      pool_.insert(pool_.begin(), std::move(*moved.rest));  // the oldest pooled memory
    }
    note_runs(out);
    return out;
  }

  // Moves the pages of `sources`, in order, to the front of the new mapping `out` (its tail keeps
  // the mapping's own fresh pages) and unmaps what could not be moved. Returns the pages moved, the
  // moves the kernel refused and the unused rest of the last source block, if any, for the pool.
  // Without mremap (outside Linux) every source is unmapped.
  struct Moved {
    std::size_t pages = 0, failures = 0;
    std::optional<Block> rest;
  };
  static Moved move_pages_into(Block& out, std::vector<Block>& sources) {
    const std::size_t page = page_bytes();
    std::size_t filled = 0;
    bool moving = true;
    Moved moved;
    std::optional<Block>& rest = moved.rest;
    for (Block& src : sources) {
      auto* base = static_cast<char*>(src.p);
      std::size_t at = 0, r = 0;  // pages and runs of `src` moved
      while (r < src.runs.size() && moving && filled < out.pages) {
        const std::size_t n = std::min(src.runs[r], out.pages - filled);
        if (out.runs.size() + 2 > kMaxRuns) {
          moving = false;
          break;
        }
        if (!move_run(base + at * page, n, static_cast<char*>(out.p) + filled * page)) {
          moving = false;
          moved.failures += kCanMove ? 1 : 0;
          break;
        }
        out.runs.push_back(n);
        filled += n;
        at += n;
        if (n < src.runs[r])
          src.runs[r] -= n;  // the run's rest stays where it is
        else
          ++r;
      }
      if (at == src.pages) continue;
      if (moving && filled == out.pages && !rest) {  // what is left of the last source goes back to the pool
        rest = Block{
            base + at * page, src.pages - at,
            std::vector<std::size_t>(src.runs.begin() + static_cast<std::ptrdiff_t>(r), src.runs.end())};
        continue;
      }
      ::munmap(base + at * page, (src.pages - at) * page);
    }
    if (filled < out.pages) out.runs.push_back(out.pages - filled);
    moved.pages = filled;
    return moved;
  }

  // One run of `n` pages from `from` to `to` (both page-aligned, `from` inside one mapping).
  static bool move_run([[maybe_unused]] void* from, [[maybe_unused]] std::size_t n,
                       [[maybe_unused]] void* to) {
#if defined(__linux__)
    const std::size_t bytes = n * page_bytes();
    return ::mremap(from, bytes, bytes, MREMAP_MAYMOVE | MREMAP_FIXED, to) != MAP_FAILED;
#else
    return false;
#endif
  }

  // Keeps an assembled block's runs while it is live (deallocate() knows only its address).
  void note_runs(Block& b) const {
    if (b.runs.size() > 1) live_runs_[b.p] = std::move(b.runs);
  }

  void give_back(void* p, std::size_t pages) const {
    std::lock_guard lk(m_);
    std::vector<std::size_t> runs{pages};
    if (auto it = live_runs_.find(p); it != live_runs_.end()) {
      runs = std::move(it->second);
      live_runs_.erase(it);
    }
    pool_.push_back({p, pages, std::move(runs)});
    stats_.live_bytes -= pages * page_bytes();
    stats_.pooled_bytes += pages * page_bytes();
  }

  mutable std::mutex m_;
  mutable std::vector<Block> pool_;  // in the order the blocks were freed
  mutable std::unordered_map<const void*, std::vector<std::size_t>> live_runs_;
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
