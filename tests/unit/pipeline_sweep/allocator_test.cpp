#include "psfcam/pipeline/allocator.hpp"

#include <gtest/gtest.h>

#include <cstdlib>
#include <cstring>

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

TEST(Allocator, AFreedFrameSizedBufferStaysInTheHeapForReuse) {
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
  const struct mallinfo2 info = mallinfo2();
  EXPECT_GE(info.fordblks, kBytes);  // kept as free heap, not returned
#endif
}

}  // namespace
}  // namespace psfcam::pipeline
