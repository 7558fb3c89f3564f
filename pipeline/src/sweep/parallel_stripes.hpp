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

template <typename Fn>
void for_each_stripe(int rows, int halo, Fn&& fn) {
  const int workers = std::max(1, cv::getNumThreads());
  // A few stripes per worker keep both cores busy when one stripe is slower.
  const int stripes = std::min(rows, workers * 2);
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
