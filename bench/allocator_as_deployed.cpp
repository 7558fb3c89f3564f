// Linked into every benchmark: the allocator setting psfcamd and psfcam make at the start of
// main() (pipeline::keep_freed_buffers), so the benchmarks time the pipelines as they run there.
#include "psfcam/pipeline/allocator.hpp"

namespace {

const bool kept = [] {
  psfcam::pipeline::keep_freed_buffers();
  return true;
}();

}  // namespace
