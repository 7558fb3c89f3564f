// Which aperture pattern an exposure saw, from the commits a coded sweep made (sync::PatternLog).
#include "psfcam/daemon/sync/pattern_log.hpp"

#include <gtest/gtest.h>

namespace psfcam::daemon::sync {
namespace {

constexpr std::int64_t ms = 1'000'000;

// Two switches 20 ms apart, each 5 ms from start to ready.
std::vector<PatternCommit> two_switches() {
  return {
      {0, "circular", 0 * ms, 5 * ms}, {1, "pair-A", 20 * ms, 25 * ms}, {2, "circular", 40 * ms, 45 * ms}};
}

TEST(PatternLog, AnExposureBetweenSwitchesSeesOnePattern) {
  const auto c = two_switches();
  EXPECT_EQ(pattern_during(c, 6 * ms, 19 * ms), "circular");
  EXPECT_EQ(pattern_during(c, 25 * ms, 40 * ms), "pair-A");  // ready at its start, next switch at its end
  EXPECT_EQ(pattern_during(c, 46 * ms, 60 * ms), "circular");
}

TEST(PatternLog, ASwitchOverlappingTheExposureMixesBothPatterns) {
  const auto c = two_switches();
  EXPECT_EQ(pattern_during(c, 10 * ms, 21 * ms), "circular→pair-A");  // the next switch starts inside
  EXPECT_EQ(pattern_during(c, 22 * ms, 30 * ms), "circular→pair-A");  // still switching at its start
}

TEST(PatternLog, BeforeTheFirstCommitNothingIsShown) {
  EXPECT_EQ(pattern_during({}, 0, 10 * ms), "none");
  EXPECT_EQ(pattern_during(two_switches(), -10 * ms, -5 * ms), "none");
  EXPECT_EQ(pattern_during(two_switches(), -10 * ms, 1 * ms), "none→circular");
}

TEST(PatternLog, TheLogReportsEveryCommitInOrder) {
  PatternLog log;
  for (const auto& c : two_switches()) log.add(c);
  const auto j = log.to_json();
  ASSERT_EQ(j.size(), 3u);
  EXPECT_EQ(j[1]["pattern"], "pair-A");
  EXPECT_EQ(j[1]["switch_start_ns"], 20 * ms);
  EXPECT_EQ(j[1]["ready_ns"], 25 * ms);
  EXPECT_EQ(log.during(6 * ms, 19 * ms), "circular");
}

}  // namespace
}  // namespace psfcam::daemon::sync
