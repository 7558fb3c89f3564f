// Checking every planned slot of a capture (SlotVerifier): complete only when each holds one frame
// within tolerance, otherwise a reason per slot.
#include "psfcam/daemon/sync/slot_verifier.hpp"

#include <gtest/gtest.h>

#include <cmath>

namespace psfcam::daemon::sync {
namespace {

constexpr double kStep = 0.01;  // mm per frame step

std::vector<SlotPlan> plan(int n, const std::string& pattern = "") {
  std::vector<SlotPlan> p;
  for (int i = 0; i < n; ++i) p.push_back({0.1 + i * kStep, pattern});
  return p;
}

Observation at(double mid_mm, std::uint64_t seq, const std::string& pattern = "") {
  Observation o;
  o.exposure_start_ns = static_cast<std::int64_t>(seq) * 1000;
  o.exposure_end_ns = o.exposure_start_ns + 500;
  o.position_start_mm = mid_mm - kStep / 2;
  o.position_mid_mm = mid_mm;
  o.position_end_mm = mid_mm + kStep / 2;
  o.pattern = pattern;
  o.sequence = seq;
  return o;
}

bool reason_has(const nlohmann::json& slot, const std::string& word) {
  for (const auto& r : slot["reasons"])
    if (r.get<std::string>().find(word) != std::string::npos) return true;
  return false;
}

TEST(SlotVerifier, EverySlotWithinToleranceIsComplete) {
  SlotVerifier v(plan(4), kStep, 0.25);
  for (int i = 0; i < 4; ++i)
    EXPECT_EQ(v.record(i, at(0.1 + i * kStep + 0.2 * kStep, static_cast<std::uint64_t>(i))),
              SlotVerifier::Outcome::accepted);
  EXPECT_TRUE(v.complete());
  EXPECT_EQ(v.missing(), 0);
  EXPECT_TRUE(v.summary().empty());
  const auto j = v.to_json();
  EXPECT_NEAR(j[2]["deviation_steps"].get<double>(), 0.2, 1e-9);
  EXPECT_TRUE(j[2]["ok"].get<bool>());
}

TEST(SlotVerifier, AMissingSlotMakesItIncompleteWithTheSlotNamed) {
  SlotVerifier v(plan(4), kStep, 0.25);
  for (int i : {0, 1, 3}) v.record(i, at(0.1 + i * kStep, static_cast<std::uint64_t>(i)));
  EXPECT_FALSE(v.complete());
  EXPECT_EQ(v.missing(), 1);
  EXPECT_EQ(v.failed(), 1);
  EXPECT_TRUE(reason_has(v.to_json()[2], "missing"));
  EXPECT_NE(v.summary().find("slot 2 missing"), std::string::npos) << v.summary();
}

TEST(SlotVerifier, AFrameOffPlanBeyondToleranceFailsItsSlot) {
  SlotVerifier v(plan(3), kStep, 0.25);
  v.record(0, at(0.1, 0));
  v.record(1, at(0.11 + 0.3 * kStep, 1));  // 0.3 steps late along the sweep
  v.record(2, at(0.12 - 0.2 * kStep, 2));
  EXPECT_EQ(v.failed(), 1);
  EXPECT_TRUE(reason_has(v.to_json()[1], "off plan"));
  EXPECT_TRUE(v.to_json()[2]["ok"].get<bool>());
}

TEST(SlotVerifier, ADuplicateFrameIsReportedAndFailsTheSlot) {
  SlotVerifier v(plan(2), kStep, 0.25);
  v.record(0, at(0.1, 7));
  EXPECT_EQ(v.record(0, at(0.1, 7)), SlotVerifier::Outcome::duplicate);
  v.record(1, at(0.11, 8));
  EXPECT_TRUE(reason_has(v.to_json()[0], "duplicate"));
  EXPECT_FALSE(v.complete());
}

TEST(SlotVerifier, TheWrongPatternFailsTheSlot) {
  SlotVerifier v({{NAN, "A"}, {NAN, "B"}}, 0.0, 0.25);
  v.record(0, at(NAN, 1, "A"));
  v.record(1, at(NAN, 2, "A"));
  EXPECT_TRUE(v.to_json()[0]["ok"].get<bool>());
  EXPECT_TRUE(reason_has(v.to_json()[1], "wrong pattern"));
  EXPECT_TRUE(v.to_json()[1]["deviation_steps"].is_null());
}

TEST(SlotVerifier, AFlaggedFaultFailsAFilledSlotAndOutsideSlotsAreRefused) {
  SlotVerifier v(plan(2), kStep, 0.25);
  v.record(0, at(0.1, 0));
  v.record(1, at(0.11, 1));
  v.flag(1, "late: frame 1 arrived 90 ms after its exposure ended");
  EXPECT_EQ(v.record(5, at(0.2, 9)), SlotVerifier::Outcome::outside);
  EXPECT_TRUE(reason_has(v.to_json()[1], "late"));
  EXPECT_EQ(v.failed(), 1);
}

TEST(SlotVerifier, NoMeasuredPositionIsOffPlan) {
  SlotVerifier v(plan(1), kStep, 0.25);
  v.record(0, at(NAN, 0));
  EXPECT_TRUE(reason_has(v.to_json()[0], "no position"));
}

}  // namespace
}  // namespace psfcam::daemon::sync
