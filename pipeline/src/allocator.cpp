#include "psfcam/pipeline/allocator.hpp"

#include <cstdlib>  // defines __GLIBC__ where glibc is the C library

#if defined(__GLIBC__)
#include <malloc.h>
#endif

namespace psfcam::pipeline {

void keep_freed_buffers() {
#if defined(__GLIBC__)
  // Blocks up to 32 MB (glibc's largest mmap threshold) come from the heap, and up to 1 GB of free
  // heap top is kept rather than trimmed.
  mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024);
  mallopt(M_TRIM_THRESHOLD, 1024 * 1024 * 1024);
#endif
}

void release_freed_buffers() {
#if defined(__GLIBC__)
  malloc_trim(0);
#endif
}

}  // namespace psfcam::pipeline
