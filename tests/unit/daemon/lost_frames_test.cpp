// Counting a camera's lost frames that were exposed during the sweep (lost_frames_in_window).
#include <gtest/gtest.h>

#include "psfcam/daemon/sequencer.hpp"

namespace psfcam::daemon {
namespace {

TEST(LostFrames, OnlyThoseExposedDuringTheRampCount) {
  const std::int64_t period = 8'333'333;  // 120 fps
  const std::int64_t begin = 1'000'000'000, end = begin + 20 * period;
  // Five lost right before a frame well inside the ramp: all five inside.
  EXPECT_EQ(lost_frames_in_window(5, begin + 10 * period, period, begin, end), 5u);
  // Twelve lost before the third frame of the ramp: two inside, ten at rest before it.
  EXPECT_EQ(lost_frames_in_window(12, begin + 2 * period + period / 2, period, begin, end), 2u);
  // A frame two periods after the ramp, three lost: the one exposed after its end does not count.
  EXPECT_EQ(lost_frames_in_window(3, end + 2 * period, period, begin, end), 2u);
  // Lost entirely before the ramp.
  EXPECT_EQ(lost_frames_in_window(21, begin - period, period, begin, end), 0u);
  // No frame rate known: every lost frame counts.
  EXPECT_EQ(lost_frames_in_window(4, begin, 0, begin, end), 4u);
}

}  // namespace
}  // namespace psfcam::daemon
