#pragma once
// Process-wide allocator setting for the image pipelines.

#include <cstddef>

namespace cv {
class MatAllocator;
}

namespace psfcam::pipeline {

// Keeps freed image buffers in the process for reuse instead of returning them to the kernel at
// once: makes image_buffer_allocator() OpenCV's default, so every cv::Mat of 1 MB or more comes
// from its pool. The pipelines allocate and free many frame-sized buffers (5 MB at 1280×1024
// float); a fresh one faulted in 4 KB pages costs about 20 ms per 5 MB on the 2-core machine.
// Smaller blocks stay in glibc's heap, which takes blocks up to 32 MB (not mmap) and keeps up to
// 1 GB of free top. What both keep is returned by release_freed_buffers(), which the daemon calls
// when a job ends. Call once, at the start of
// main(); the heap settings are a no-op outside glibc, and the pool is not made the default under
// AddressSanitizer (which then keeps checking image buffers).
void keep_freed_buffers();

// For a long-running process that calls release_freed_buffers() between jobs: every thread
// allocates from glibc's main arena. malloc_trim returns free pages inside any arena but the free
// top of the main arena only; a per-thread arena keeps its high-water mark for good (in psfcamd
// about 30 MB at full size, creeping up from job to job). Call at the start of main(), before any
// thread is started; a no-op outside glibc.
void use_one_heap_arena();

// Returns the freed memory kept by keep_freed_buffers() to the kernel: every pooled image buffer
// and glibc's free heap (malloc_trim). Live buffers are untouched; the next allocations map
// theirs afresh (with huge pages, about 0.3 ms per MB). Thread-safe.
void release_freed_buffers();

// A cv::MatAllocator for image buffers. Blocks of 1 MB or more are mapped on their own, 2 MB-aligned,
// with their whole 2 MB units advised as transparent huge pages (one fault per 2 MB instead of
// 512; advice only, small pages where the kernel refuses) and the remainder in the kernel's pages
// (sysconf's page size: 4 KB on x86-64, 4, 16 or 64 KB on arm64), so that a block is resident for
// what it holds and no more. A freed block is kept in a pool for the next Mat of the same mapped
// size. A request of another size takes the pooled blocks' pages over, oldest first: on Linux they
// are moved into its new mapping (mremap: no copy, and no zeroing of fresh pages, which costs the
// 2-core VM 0.3–3 ms per MB), with only what they lack faulted in afresh and the rest of the last
// block left pooled; an assembled block is at most 32 mappings. So the pool never makes the
// process bigger than its largest working set, and the pipelines' stages, each with buffers of its
// own sizes, reuse each other's memory. Smaller blocks come from OpenCV's own allocator.
// Thread-safe; lives for the whole process (Mats may outlive static destructors).
cv::MatAllocator* image_buffer_allocator();

struct ImageBufferPoolStats {
  std::size_t live_bytes = 0;    // mapped for Mats alive now
  std::size_t pooled_bytes = 0;  // freed, mapped, kept for reuse
  std::size_t reused = 0;        // allocations served from the pool
  std::size_t mapped = 0;        // allocations that mapped a new block
  std::size_t moved_bytes = 0;   // pooled pages moved into new blocks instead of faulted in afresh
  std::size_t failed_moves = 0;  // moves the kernel refused (those pages were unmapped instead)
};
ImageBufferPoolStats image_buffer_pool_stats();

}  // namespace psfcam::pipeline
