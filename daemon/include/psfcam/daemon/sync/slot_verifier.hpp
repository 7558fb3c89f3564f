#pragma once
// Checks every planned slot of a capture against what was captured for it: the exposure window on
// the host clock, the actuator position at exposure start, middle and end, the aperture pattern
// shown, and the deviation of the mid-exposure position from the plan in frame steps. A capture is
// complete only when every slot holds one frame within the rig's tolerance; otherwise each failed
// slot says why (missing, off plan, wrong pattern, late, duplicate).

#include <cstdint>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace psfcam::daemon::sync {

struct SlotPlan {
  double commanded_mm = 0;  // NaN when the slot has no planned position (pair modes)
  std::string pattern;      // aperture pattern label the slot needs; empty: none
};

// What was measured for one frame. Positions are NaN without a focus actuator.
struct Observation {
  std::int64_t exposure_start_ns = 0, exposure_end_ns = 0;  // host CLOCK_MONOTONIC
  double position_start_mm = 0, position_mid_mm = 0, position_end_mm = 0;
  std::string pattern;  // shown during the whole exposure; "mixed" when it changed during it
  std::uint64_t sequence = 0;
};

class SlotVerifier {
 public:
  // step_mm: one frame step of the actuator (0: no position check); tolerance in steps.
  SlotVerifier(std::vector<SlotPlan> plan, double step_mm, double tolerance_steps);

  enum class Outcome { accepted, duplicate, outside };
  // The frame for `slot`: accepted when the slot was empty, duplicate when it already holds one
  // (the slot is then marked failed), outside when there is no such slot.
  Outcome record(int slot, const Observation& obs);
  // A fault seen for a slot (a late frame, a trigger the camera missed): the slot fails.
  void flag(int slot, const std::string& reason);

  int slots() const { return static_cast<int>(plan_.size()); }
  bool filled(int slot) const;
  bool flagged(int slot) const;  // a fault was flagged for it
  int filled_count() const;
  int missing() const;
  int failed() const;  // slots not ok (missing included)
  bool complete() const { return failed() == 0; }
  // The mid-exposure deviations of the filled slots (steps, signed along the plan).
  std::vector<double> deviations() const;
  // One entry per slot: {slot, ok, reasons[], commanded_mm, sequence, exposure_start_ns,
  // exposure_end_ns, position_mm {start, mid, end}, pattern, deviation_steps}.
  nlohmann::json to_json() const;
  // "2 of 40 slots failed: slot 3 missing; slot 7 off plan by 0.42 steps (tolerance 0.25)".
  std::string summary() const;
  double tolerance_steps() const { return tolerance_; }

 private:
  struct Slot {
    bool filled = false;
    Observation obs;
    double deviation = 0;
    std::vector<std::string> reasons;
  };
  std::vector<std::string> reasons(std::size_t i) const;
  std::vector<SlotPlan> plan_;
  std::vector<Slot> slots_;
  double step_, tolerance_;
};

}  // namespace psfcam::daemon::sync
