#pragma once

// Focal-sweep planning: complete, non-overlapping focus sampling of a depth range (thesis §6.2,
// eq 6.3–6.12). Pure math, no I/O.
//
// Conventions (see optics/README.md):
// - The sweep runs from near focus to far focus: frame 0 has the nearest in-focus distance (largest
//   lens–sensor distance u), u decreases by step_mm = 2·c·N per frame (eq 6.11) at constant speed
//   s = 2·c·N·P (eq 6.12).
// - The LAST frame is anchored so its depth of field ends exactly at z_max (for z_max = ∞: the sensor
//   at f + c·N, focused at the exact hyperfocal distance); frames are then laid back towards the near
//   end until the first one's DOF reaches z_min. With every u ≥ f·(1 + cN/f) the constant step leaves
//   no gap between consecutive DOFs (exact thin lens, eq 6.7), only an overlap that grows with u.
// - Times: t_mid_s = 0 at frame 0's mid-exposure; frame i at i/P.
// - Each exposure (exposure_s, default the full frame period) happens while moving at cruise speed, so
//   the constant-speed segment spans frame 0's exposure start to the last frame's exposure end; the
//   run-up v²/2a precedes it and an equal run-out follows it, and both must fit the actuator travel.

#include <limits>
#include <optional>
#include <string>
#include <vector>

namespace psfcam::optics {

enum class FocusMechanism { sensor, lens };

struct SweepRequest {
  double focal_length_mm = 9.0, f_number = 1.4, pixel_pitch_um = 2.2, coc_px = 2.0, frame_rate_hz = 120.0;
  double z_min_m = 0.4, z_max_m = std::numeric_limits<double>::infinity();
  FocusMechanism mechanism = FocusMechanism::sensor;
  // Exposure per frame, s; 0 means the full frame period 1/P (the thesis's streaming sensor).
  double exposure_s = 0;
  // Optional limit on the whole sweep's duration (e.g. to bound scene motion within one sweep).
  std::optional<double> max_total_time_s;
  // plan_sweep refuses (std::length_error) a sweep of more frames than this before building any.
  int max_frames = 1'000'000;
};

// The actuator as the rig profile describes it; actuator units map to lens-sensor distance by
// u = lens_sensor_mm_at_zero + mm_per_unit * position.
struct ActuatorEnvelope {
  double min_mm = 0, max_mm = 1, max_speed_mm_s = 10, max_accel_mm_s2 = 500;
  double lens_sensor_mm_at_zero = 9.0, mm_per_unit = 1.0;
};

struct SweepFrame {
  int index = 0;
  double lens_sensor_mm = 0;  // u at mid-exposure
  double actuator_mm =
      0;               // actuator position at mid-exposure (lens_sensor_mm_at_zero-based; 0 without envelope)
  double t_mid_s = 0;  // mid-exposure time; 0 at frame 0's mid-exposure
  double focus_distance_m = 0;  // in-focus object distance (+inf allowed)
  double z_near_m = 0,
         z_far_m = 0;  // depth range this frame covers (its exact thin-lens DOF at mid-exposure)
};

struct PlanViolation {
  std::string limit;  // "travel", "speed", "acceleration", "frame_rate", "time_budget"
  std::string message;
};

struct SweepPlan {
  double step_mm = 0;     // δu = 2·c·N (eq 6.11), c in mm
  double speed_mm_s = 0;  // s = 2·c·N·P (eq 6.12), lens-sensor distance per second
  int frame_count = 0;
  double total_time_s = 0;  // frame_count / P
  double u_start_mm = 0, u_end_mm = 0;
  double actuator_start_mm = 0, actuator_end_mm = 0;  // positions of the first/last frame (mid-exposure)
  double actuator_speed_mm_s = 0;                     // in actuator units/s (magnitude)
  double run_up_mm = 0;  // distance the actuator needs to reach cruise speed (v²/2a) before frame 0
  std::vector<SweepFrame> frames;
  std::vector<PlanViolation> violations;  // empty when feasible
  std::vector<std::string> suggestions;   // what would make it fit
  bool feasible() const { return violations.empty(); }

  // Added detail.
  double coc_mm = 0;          // circle of confusion c = coc_px · pitch
  double exposure_s = 0;      // exposure used for the constant-speed segment
  double run_up_s = 0;        // v/a, time to reach cruise speed (and to stop again)
  double covered_near_m = 0;  // nearest distance in any frame's DOF (≤ z_min)
  double covered_far_m = 0;   // farthest distance in any frame's DOF (≥ z_max; +inf allowed)
  // Actuator positions the move needs: run-up start and run-out end (equal to the first/last frame
  // positions without an envelope).
  double actuator_run_up_start_mm = 0, actuator_run_out_end_mm = 0;
};

// Throws std::invalid_argument naming the parameter for nonsensical input (non-positive optics or
// frame rate, z_min_m not beyond the focal length, z_max_m <= z_min_m, exposure_s < 0, an envelope
// with max_mm <= min_mm, non-positive speed/acceleration or mm_per_unit == 0).
// Physical limits that the request exceeds are reported in SweepPlan::violations, never thrown.
// Throws std::length_error when the sweep needs more than request.max_frames frames (see
// sweep_frame_count), before any frame is built.
SweepPlan plan_sweep(const SweepRequest& request,
                     const std::optional<ActuatorEnvelope>& actuator = std::nullopt);

// The number of frames plan_sweep would lay out, in closed form (eq 6.11 steps between the two
// DOF anchors) and as a double, so a request of astronomically many frames (a tiny coc_px) is
// counted without building them. Validates like plan_sweep (std::invalid_argument).
double sweep_frame_count(const SweepRequest& request);

}  // namespace psfcam::optics
