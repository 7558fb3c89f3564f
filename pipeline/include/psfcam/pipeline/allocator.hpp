#pragma once
// Process-wide allocator setting for the image pipelines.

namespace psfcam::pipeline {

// Keeps freed image buffers in the process for reuse instead of returning them to the kernel at
// once. The pipelines allocate and free many frame-sized buffers (5 MB at 1280×1024 float); with
// glibc's defaults each large one is mapped afresh or the heap top is trimmed, and the first touch
// of every page faults again. On the 2-core machine that cost about 20 ms per 5 MB buffer: the
// offline sweep of a 1280×1024 session took 1.9 s with the defaults and 1.2 s with this. The price
// is that the process keeps up to its peak working set until it exits (the pipelines' peak stays
// bounded by their budgets). Call once, at the start of main(); a no-op outside glibc.
void keep_freed_buffers();

// Returns the freed heap kept by keep_freed_buffers() to the kernel (malloc_trim). For the rare
// release of a large transient, such as the unread replies of a client that was disconnected;
// the next capture then faults its buffers in afresh. A no-op outside glibc.
void release_freed_buffers();

}  // namespace psfcam::pipeline
