#include "psfcam/optics/sweep_plan.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>
#include <string>

#include "psfcam/optics/thin_lens.hpp"

namespace psfcam::optics {
namespace {

void require_positive_finite(double value, const char* name) {
  if (!(value > 0) || std::isinf(value)) {
    throw std::invalid_argument(std::string(name) + " must be a positive finite number, got " +
                                std::to_string(value));
  }
}

std::string format(const char* fmt, double a) {
  char buf[160];
  std::snprintf(buf, sizeof buf, fmt, a);
  return buf;
}

std::string format(const char* fmt, double a, double b) {
  char buf[200];
  std::snprintf(buf, sizeof buf, fmt, a, b);
  return buf;
}

std::string format(const char* fmt, double a, double b, double c) {
  char buf[240];
  std::snprintf(buf, sizeof buf, fmt, a, b, c);
  return buf;
}

void validate(const SweepRequest& r) {
  require_positive_finite(r.focal_length_mm, "focal_length_mm");
  require_positive_finite(r.f_number, "f_number");
  require_positive_finite(r.pixel_pitch_um, "pixel_pitch_um");
  require_positive_finite(r.coc_px, "coc_px");
  require_positive_finite(r.frame_rate_hz, "frame_rate_hz");
  if (std::isnan(r.z_min_m) || std::isinf(r.z_min_m) || !(r.z_min_m * 1e3 > r.focal_length_mm)) {
    throw std::invalid_argument("z_min_m must be finite and beyond the focal length, got " +
                                std::to_string(r.z_min_m));
  }
  if (std::isnan(r.z_max_m) || !(r.z_max_m > r.z_min_m)) {
    throw std::invalid_argument("z_max_m must exceed z_min_m, got " + std::to_string(r.z_max_m));
  }
  if (std::isnan(r.exposure_s) || r.exposure_s < 0 || std::isinf(r.exposure_s)) {
    throw std::invalid_argument("exposure_s must be >= 0 (0 = full frame period), got " +
                                std::to_string(r.exposure_s));
  }
  if (r.max_total_time_s) require_positive_finite(*r.max_total_time_s, "max_total_time_s");
  const double coc_mm = r.coc_px * r.pixel_pitch_um * 1e-3;
  if (!(coc_mm * r.f_number < r.focal_length_mm)) {
    throw std::invalid_argument("coc_px too large for this lens: c·N must be below the focal length");
  }
}

void validate(const ActuatorEnvelope& a) {
  if (std::isnan(a.min_mm) || std::isnan(a.max_mm) || std::isinf(a.min_mm) || std::isinf(a.max_mm) ||
      !(a.max_mm > a.min_mm)) {
    throw std::invalid_argument("actuator max_mm must exceed min_mm");
  }
  require_positive_finite(a.max_speed_mm_s, "actuator max_speed_mm_s");
  require_positive_finite(a.max_accel_mm_s2, "actuator max_accel_mm_s2");
  require_positive_finite(a.lens_sensor_mm_at_zero, "actuator lens_sensor_mm_at_zero");
  if (std::isnan(a.mm_per_unit) || std::isinf(a.mm_per_unit) || a.mm_per_unit == 0) {
    throw std::invalid_argument("actuator mm_per_unit must be a non-zero finite number");
  }
}

// Lens–sensor distances of the two anchors of the sweep, from the exact reciprocal DOF
// (eq 6.3–6.4 with û·c/A = k·û, k = c·N/f): near limit ẑ1 = f̂ − û(1 − k), far limit ẑ2 = f̂ − û(1 + k).
struct Anchors {
  double u_near_mm;  // sensor position whose DOF starts exactly at z_min
  double u_far_mm;   // sensor position whose DOF ends exactly at z_max (∞: f·(1 + k))
};

Anchors sweep_anchors(const SweepRequest& r, double k) {
  const double v_near = lens_sensor_for_focus_mm(r.focal_length_mm, r.z_min_m);
  const double v_far = lens_sensor_for_focus_mm(r.focal_length_mm, r.z_max_m);
  return {v_near * (1 - k), v_far * (1 + k)};
}

double actuator_position(const ActuatorEnvelope& a, double lens_sensor_mm) {
  return (lens_sensor_mm - a.lens_sensor_mm_at_zero) / a.mm_per_unit;
}

double lens_sensor_at(const ActuatorEnvelope& a, double position) {
  return a.lens_sensor_mm_at_zero + a.mm_per_unit * position;
}

// The depth range the actuator's travel can sample (ignoring run-up), for the travel suggestion.
void suggest_reachable_range(const SweepRequest& r, const ActuatorEnvelope& a, double coc_mm,
                             SweepPlan& plan) {
  const double u_lo = std::min(lens_sensor_at(a, a.min_mm), lens_sensor_at(a, a.max_mm));
  const double u_hi = std::max(lens_sensor_at(a, a.min_mm), lens_sensor_at(a, a.max_mm));
  if (u_hi <= r.focal_length_mm) {
    plan.suggestions.push_back(
        "the actuator travel never focuses a finite distance (lens-sensor distance <= f); "
        "fix lens_sensor_mm_at_zero/mm_per_unit in the rig profile");
    return;
  }
  const double near_m = reciprocal_dof(r.focal_length_mm, r.f_number, coc_mm, u_hi).near_m();
  const double far_m =
      reciprocal_dof(r.focal_length_mm, r.f_number, coc_mm, std::max(u_lo, r.focal_length_mm)).far_m();
  plan.suggestions.push_back(
      format("narrow the depth range to what the travel reaches: %.4g m to %.4g m", near_m, far_m));
}

// Shift of the actuator zero that would fit [lo, hi] (actuator units) inside the travel, if its length fits.
void suggest_zero_shift(const ActuatorEnvelope& a, double lo, double hi, SweepPlan& plan) {
  if (hi - lo > a.max_mm - a.min_mm) {
    plan.suggestions.push_back(
        format("the move needs %.4g actuator units but the travel is %.4g: "
               "use a shorter depth range or a longer-travel actuator",
               hi - lo, a.max_mm - a.min_mm));
    return;
  }
  const double shift =
      lo < a.min_mm ? a.min_mm - lo : a.max_mm - hi;  // actuator units to add to every position
  const double new_zero = a.lens_sensor_mm_at_zero - shift * a.mm_per_unit;
  plan.suggestions.push_back(
      format("re-mount the actuator so lens_sensor_mm_at_zero = %.5g mm (positions shift by %+.4g units)",
             new_zero, shift));
}

void check_envelope(const SweepRequest& r, const ActuatorEnvelope& a, SweepPlan& plan) {
  const double half_exposure_mm = plan.speed_mm_s * plan.exposure_s / 2;
  // Motion is towards smaller u: exposure of frame 0 starts at u_start + half, the last ends at u_end − half.
  const double first_edge = actuator_position(a, plan.u_start_mm + half_exposure_mm);
  const double last_edge = actuator_position(a, plan.u_end_mm - half_exposure_mm);
  const double direction = last_edge >= first_edge ? 1.0 : -1.0;
  plan.actuator_run_up_start_mm = first_edge - direction * plan.run_up_mm;
  plan.actuator_run_out_end_mm = last_edge + direction * plan.run_up_mm;

  const auto inside = [&](double p) { return p >= a.min_mm - 1e-12 && p <= a.max_mm + 1e-12; };
  const double seg_lo = std::min(first_edge, last_edge), seg_hi = std::max(first_edge, last_edge);
  const double move_lo = std::min(plan.actuator_run_up_start_mm, plan.actuator_run_out_end_mm);
  const double move_hi = std::max(plan.actuator_run_up_start_mm, plan.actuator_run_out_end_mm);

  if (!inside(seg_lo) || !inside(seg_hi)) {
    plan.violations.push_back(
        {"travel", format("the exposures need actuator positions %.5g to %.5g, outside the travel "
                          "[%.5g, ...]",
                          seg_lo, seg_hi, a.min_mm) +
                       format(" (max %.5g)", a.max_mm)});
    suggest_reachable_range(r, a, plan.coc_mm, plan);
    suggest_zero_shift(a, move_lo, move_hi, plan);
  } else if (!inside(move_lo) || !inside(move_hi)) {
    const double margin_up = direction > 0 ? first_edge - a.min_mm : a.max_mm - first_edge;
    const double margin_out = direction > 0 ? a.max_mm - last_edge : last_edge - a.min_mm;
    plan.violations.push_back(
        {"acceleration",
         format("reaching %.4g units/s at %.4g units/s² needs a run-up and run-out of %.4g units each",
                plan.actuator_speed_mm_s, a.max_accel_mm_s2, plan.run_up_mm) +
             format("; the travel leaves %.4g before and %.4g after the exposures", margin_up, margin_out)});
    const double margin = std::min(margin_up, margin_out);
    if (margin > 0) {
      // v²/2a <= margin  ->  v <= sqrt(2·a·margin); P = v·|mm_per_unit| / δu (eq 6.12).
      const double v_max = std::sqrt(2 * a.max_accel_mm_s2 * margin);
      const double fps = v_max * std::abs(a.mm_per_unit) / plan.step_mm;
      plan.suggestions.push_back(format("lower the frame rate to %.4g fps (sweep %.4g s) so the run-up fits",
                                        fps, plan.frame_count / fps));
    }
    suggest_zero_shift(a, move_lo, move_hi, plan);
  }

  if (plan.actuator_speed_mm_s > a.max_speed_mm_s) {
    plan.violations.push_back(
        {"speed", format("the sweep needs %.4g units/s, the actuator reaches %.4g units/s",
                         plan.actuator_speed_mm_s, a.max_speed_mm_s)});
    const double fps = a.max_speed_mm_s * std::abs(a.mm_per_unit) / plan.step_mm;
    plan.suggestions.push_back(format("lower the frame rate to %.4g fps (same %g frames, sweep %.4g s)", fps,
                                      plan.frame_count, plan.frame_count / fps));
  }
}

void check_timing(const SweepRequest& r, SweepPlan& plan) {
  const double period_s = 1.0 / r.frame_rate_hz;
  if (r.exposure_s > period_s) {
    plan.violations.push_back({"frame_rate", format("exposure %.4g s is longer than the frame period %.4g s",
                                                    r.exposure_s, period_s)});
    plan.suggestions.push_back(format("lower the frame rate to %.4g fps or shorten the exposure to %.4g s",
                                      1.0 / r.exposure_s, period_s));
  }
  if (!r.max_total_time_s || plan.total_time_s <= *r.max_total_time_s) return;
  const double budget_s = *r.max_total_time_s;
  plan.violations.push_back({"time_budget", format("the sweep takes %.4g s (%g frames), the budget is %.4g s",
                                                   plan.total_time_s, plan.frame_count, budget_s)});
  plan.suggestions.push_back(format("raise the frame rate to %.4g fps (sweep speed %.4g mm/s)",
                                    plan.frame_count / budget_s, plan.step_mm * plan.frame_count / budget_s));
  const int frames_in_budget = static_cast<int>(std::floor(budget_s * r.frame_rate_hz + 1e-9));
  if (frames_in_budget >= 2) {
    // Same span with fewer frames: each step grows from δu to span/(n'−1); the excess is a focus gap.
    const double span_mm = plan.u_start_mm - plan.u_end_mm;
    const double step_mm = span_mm / (frames_in_budget - 1);
    const double gap_mm = std::max(0.0, step_mm - plan.step_mm);
    plan.suggestions.push_back(
        format("accept focus gaps of %.4g mm lens-sensor distance (%.3g%% of each step) with %g frames",
               gap_mm, 100 * gap_mm / step_mm, frames_in_budget));
  }
  const int sweeps = static_cast<int>(std::ceil(plan.total_time_s / budget_s - 1e-9));
  plan.suggestions.push_back(
      format("split the range into %g sweeps of at most %.4g s each", sweeps, budget_s));
}

// Enough constant steps from the far anchor to reach the near anchor (the first frame overshoots
// towards near by less than one step). A double: a tiny step gives a count far beyond int.
double frame_count_for(const Anchors& anchors, double step_mm) {
  const double span_mm = anchors.u_near_mm - anchors.u_far_mm;
  return span_mm > 0 ? std::ceil(span_mm / step_mm - 1e-9) + 1 : 1;
}

}  // namespace

double sweep_frame_count(const SweepRequest& request) {
  validate(request);
  const double coc_mm = request.coc_px * request.pixel_pitch_um * 1e-3;
  const double step_mm = 2 * coc_mm * request.f_number;  // eq 6.11
  return frame_count_for(sweep_anchors(request, coc_mm * request.f_number / request.focal_length_mm),
                         step_mm);
}

SweepPlan plan_sweep(const SweepRequest& request, const std::optional<ActuatorEnvelope>& actuator) {
  validate(request);
  if (actuator) validate(*actuator);

  const double f = request.focal_length_mm, n = request.f_number, p = request.frame_rate_hz;
  SweepPlan plan;
  plan.coc_mm = request.coc_px * request.pixel_pitch_um * 1e-3;
  plan.step_mm = 2 * plan.coc_mm * n;  // eq 6.11
  plan.speed_mm_s = plan.step_mm * p;  // eq 6.12
  plan.exposure_s = request.exposure_s > 0 ? request.exposure_s : 1.0 / p;

  const double k = plan.coc_mm * n / f;
  const Anchors anchors = sweep_anchors(request, k);
  const double count = frame_count_for(anchors, plan.step_mm);
  if (!(count <= request.max_frames))
    throw std::length_error(
        format("the sweep needs %.4g frames, more than the %g allowed", count, request.max_frames));
  plan.frame_count = static_cast<int>(count);
  plan.total_time_s = plan.frame_count / p;
  plan.u_end_mm = anchors.u_far_mm;
  plan.u_start_mm = anchors.u_far_mm + (plan.frame_count - 1) * plan.step_mm;

  plan.frames.reserve(static_cast<std::size_t>(plan.frame_count));
  for (int i = 0; i < plan.frame_count; ++i) {
    SweepFrame frame;
    frame.index = i;
    frame.lens_sensor_mm = plan.u_start_mm - i * plan.step_mm;
    frame.t_mid_s = i / p;
    frame.focus_distance_m = focus_distance_m(f, frame.lens_sensor_mm);
    const ReciprocalDof dof = reciprocal_dof(f, n, plan.coc_mm, frame.lens_sensor_mm);
    frame.z_near_m = dof.near_m();
    frame.z_far_m = dof.far_m();
    if (actuator) frame.actuator_mm = actuator_position(*actuator, frame.lens_sensor_mm);
    plan.frames.push_back(frame);
  }
  plan.covered_near_m = plan.frames.front().z_near_m;
  plan.covered_far_m = plan.frames.back().z_far_m;

  if (actuator) {
    plan.actuator_start_mm = plan.frames.front().actuator_mm;
    plan.actuator_end_mm = plan.frames.back().actuator_mm;
    plan.actuator_speed_mm_s = plan.speed_mm_s / std::abs(actuator->mm_per_unit);
    plan.run_up_mm = plan.actuator_speed_mm_s * plan.actuator_speed_mm_s / (2 * actuator->max_accel_mm_s2);
    plan.run_up_s = plan.actuator_speed_mm_s / actuator->max_accel_mm_s2;
    check_envelope(request, *actuator, plan);
  } else {
    plan.actuator_speed_mm_s = plan.speed_mm_s;
  }
  check_timing(request, plan);
  return plan;
}

}  // namespace psfcam::optics
