#pragma once
// Internal: split an image into horizontal stripes for the two cores. Each stripe is handed its
// output rows and the rows it must read (the output rows plus `halo` rows each side, clipped to
// the image), so filters run on a stripe give the same result as on the whole image.

#include <algorithm>
#include <opencv2/core.hpp>

namespace psfcam::pipeline::sweep::detail {

struct Stripe {
  int begin = 0, end = 0;            // output rows
  int read_begin = 0, read_end = 0;  // rows to read (with halo)
};

// `max_rows`: no stripe has more output rows than this (more stripes then, handed to the workers in
// turn), for a pass whose per-row state should stay in the cores' caches.
template <typename Fn>
void for_each_stripe(int rows, int halo, Fn&& fn, int max_rows = 0) {
  const int workers = std::max(1, cv::getNumThreads());
  // A few stripes per worker keep both cores busy when one stripe is slower.
  int stripes = workers * 2;
  if (max_rows > 0) stripes = std::max(stripes, (rows + max_rows - 1) / max_rows);
  stripes = std::min(rows, stripes);
  cv::parallel_for_(
      cv::Range(0, stripes),
      [&](const cv::Range& range) {
        for (int s = range.start; s < range.end; ++s) {
          Stripe st;
          st.begin = rows * s / stripes;
          st.end = rows * (s + 1) / stripes;
          st.read_begin = std::max(0, st.begin - halo);
          st.read_end = std::min(rows, st.end + halo);
          fn(st);
        }
      },
      stripes);
}

}  // namespace psfcam::pipeline::sweep::detail
