// Placing a free-running camera's sweep frames in schedule slots (SweepSlots).
#include "psfcam/daemon/sequencer.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

namespace psfcam::daemon {
namespace {

// Frames one step apart at a phase of `phase` steps, with readback noise of `jitter` steps, from
// two steps before the first slot to two after the last. Returns the slot of each frame (−1 run-up,
// −2 done).
std::vector<int> place_all(int n, double phase, double jitter, unsigned seed) {
  const double step = 0.0123;
  SweepSlots slots(n, step);
  std::mt19937 rng(seed);
  std::normal_distribution<double> noise(0.0, jitter * step);
  std::vector<int> out;
  for (int k = -2; k < n + 2; ++k) {
    const auto at = slots.place((k + phase) * step + noise(rng));
    if (at.where == SweepSlots::Where::done) {
      out.push_back(-2);
      break;
    }
    out.push_back(at.where == SweepSlots::Where::slot ? at.slot : -1);
  }
  return out;
}

// Half a step off the schedule with 5 % readback noise, nearest-slot rounding gives each frame
// either slot with probability ~½; the phase lock must still give every slot exactly one frame.
TEST(SweepSlots, FramesHalfAStepOffFillEverySlotOnce) {
  for (double phase : {-0.49, -0.3, 0.0, 0.3, 0.49}) {
    for (unsigned seed = 1; seed <= 20; ++seed) {
      const std::vector<int> placed = place_all(17, phase, 0.05, seed);
      std::vector<int> hits(17, 0);
      for (int s : placed)
        if (s >= 0) ++hits[static_cast<std::size_t>(s)];
      for (int s = 0; s < 17; ++s) EXPECT_EQ(hits[static_cast<std::size_t>(s)], 1) << "phase " << phase << " seed " << seed << " slot " << s;
    }
  }
}

TEST(SweepSlots, RunUpFramesAreSkippedAndTheSweepEndsAfterTheLastSlot) {
  const double step = 0.01;
  SweepSlots slots(3, step);
  EXPECT_TRUE(std::isnan(slots.phase_steps()));
  EXPECT_EQ(slots.place(-0.02).where, SweepSlots::Where::run_up);
  EXPECT_EQ(slots.place(-0.0051).where, SweepSlots::Where::run_up);  // just beyond half a step
  const auto first = slots.place(-0.004);                              // 0.4 step before slot 0
  ASSERT_EQ(first.where, SweepSlots::Where::slot);
  EXPECT_EQ(first.slot, 0);
  EXPECT_NEAR(slots.phase_steps(), -0.4, 1e-9);
  EXPECT_EQ(slots.place(0.006).slot, 1);
  EXPECT_EQ(slots.place(0.016).slot, 2);
  EXPECT_EQ(slots.place(0.026).where, SweepSlots::Where::done);
}

// A first frame seen well past slot 0 (the one before it was dropped) takes the slot it is at.
TEST(SweepSlots, AFirstFrameWellPastTheStartTakesItsOwnSlot) {
  SweepSlots slots(5, 0.01);
  const auto first = slots.place(0.021);
  ASSERT_EQ(first.where, SweepSlots::Where::slot);
  EXPECT_EQ(first.slot, 2);
  EXPECT_NEAR(slots.phase_steps(), 0.1, 1e-9);
  EXPECT_EQ(slots.place(0.031).slot, 3);
}

// Frames lost while the stage is at rest before the ramp are not sweep frames: a daemon's first
// capture can lose some while it allocates the live buffers (the camera free-runs meanwhile).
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
