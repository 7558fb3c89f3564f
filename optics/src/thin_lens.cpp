#include "psfcam/optics/thin_lens.hpp"

#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

namespace psfcam::optics {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

void require_positive(double value, const char* name) {
  if (!(value > 0) || std::isnan(value) || std::isinf(value)) {
    throw std::invalid_argument(std::string(name) + " must be a positive finite number, got " +
                                std::to_string(value));
  }
}

void require_object_beyond_focus(double focal_length_mm, double object_distance_mm, const char* name) {
  if (std::isnan(object_distance_mm) || !(object_distance_mm > focal_length_mm)) {
    throw std::invalid_argument(std::string(name) + " must exceed the focal length (" +
                                std::to_string(focal_length_mm) + " mm), got " +
                                std::to_string(object_distance_mm) + " mm");
  }
}

}  // namespace

double image_distance_mm(double focal_length_mm, double object_distance_mm) {
  require_positive(focal_length_mm, "focal_length_mm");
  require_object_beyond_focus(focal_length_mm, object_distance_mm, "object_distance_mm");
  if (std::isinf(object_distance_mm)) return focal_length_mm;
  // 1/f = 1/u + 1/z  ->  u = f·z / (z − f)
  return focal_length_mm * object_distance_mm / (object_distance_mm - focal_length_mm);
}

double focus_distance_m(double focal_length_mm, double lens_sensor_mm) {
  require_positive(focal_length_mm, "focal_length_mm");
  require_positive(lens_sensor_mm, "lens_sensor_mm");
  if (lens_sensor_mm <= focal_length_mm) return kInf;
  return focal_length_mm * lens_sensor_mm / (lens_sensor_mm - focal_length_mm) * 1e-3;
}

double lens_sensor_for_focus_mm(double focal_length_mm, double object_distance_m) {
  require_positive(focal_length_mm, "focal_length_mm");
  require_object_beyond_focus(focal_length_mm, object_distance_m * 1e3, "object_distance_m");
  return image_distance_mm(focal_length_mm, object_distance_m * 1e3);
}

double hyperfocal_distance_m(double focal_length_mm, double f_number, double coc_mm) {
  require_positive(focal_length_mm, "focal_length_mm");
  require_positive(f_number, "f_number");
  require_positive(coc_mm, "coc_mm");
  return focal_length_mm * focal_length_mm / (f_number * coc_mm) * 1e-3;
}

double depth_of_field_m(double focal_length_mm, double f_number, double coc_mm, double object_distance_m) {
  const double hyperfocal_m = hyperfocal_distance_m(focal_length_mm, f_number, coc_mm);
  require_object_beyond_focus(focal_length_mm, object_distance_m * 1e3, "object_distance_m");
  if (object_distance_m >= hyperfocal_m) return kInf;
  const double f = focal_length_mm, n = f_number, c = coc_mm, z = object_distance_m * 1e3;
  // eq 2.2: DOF ≈ 2Ncf²z² / (f⁴ − N²c²z²)
  const double dof_mm = 2 * n * c * f * f * z * z / (f * f * f * f - n * n * c * c * z * z);
  return dof_mm * 1e-3;
}

double reciprocal_dof_half_width_diopter(double focal_length_mm, double f_number, double coc_mm,
                                         double lens_sensor_mm) {
  require_positive(focal_length_mm, "focal_length_mm");
  require_positive(f_number, "f_number");
  require_positive(coc_mm, "coc_mm");
  require_positive(lens_sensor_mm, "lens_sensor_mm");
  const double aperture_mm = focal_length_mm / f_number;
  // eq 6.3: half-width û·c/A; û in 1/mm, ×1000 for dioptres.
  return coc_mm / (aperture_mm * lens_sensor_mm) * 1e3;
}

ReciprocalDof reciprocal_dof(double focal_length_mm, double f_number, double coc_mm, double lens_sensor_mm) {
  const double half = reciprocal_dof_half_width_diopter(focal_length_mm, f_number, coc_mm, lens_sensor_mm);
  ReciprocalDof dof;
  // Reciprocal thin lens f̂ = û + ẑ; may be negative when the sensor is inside the focal length.
  dof.focus_diopter = (1.0 / focal_length_mm - 1.0 / lens_sensor_mm) * 1e3;
  dof.near_diopter = dof.focus_diopter + half;  // eq 6.3
  dof.far_diopter = dof.focus_diopter - half;   // eq 6.4
  return dof;
}

double ReciprocalDof::near_m() const { return near_diopter > 0 ? 1.0 / near_diopter : kInf; }

double ReciprocalDof::far_m() const {
  return far_diopter > 1e-9 * width_diopter() ? 1.0 / far_diopter : kInf;
}

DofLimits dof_limits_m(double focal_length_mm, double f_number, double coc_mm, double object_distance_m) {
  const double lens_sensor_mm = lens_sensor_for_focus_mm(focal_length_mm, object_distance_m);
  const ReciprocalDof dof = reciprocal_dof(focal_length_mm, f_number, coc_mm, lens_sensor_mm);
  DofLimits limits;
  limits.near_m = dof.near_m();
  limits.far_m = dof.far_m();
  return limits;
}

double blur_diameter_px(double focal_length_mm, double f_number, double pixel_pitch_um, double lens_sensor_mm,
                        double object_distance_m) {
  require_positive(focal_length_mm, "focal_length_mm");
  require_positive(f_number, "f_number");
  require_positive(pixel_pitch_um, "pixel_pitch_um");
  require_positive(lens_sensor_mm, "lens_sensor_mm");
  const double v_mm = lens_sensor_for_focus_mm(focal_length_mm, object_distance_m);
  const double aperture_mm = focal_length_mm / f_number;
  // b = A·(s − v)/v (similar triangles of the light cone behind the lens), signed.
  const double blur_mm = aperture_mm * (lens_sensor_mm - v_mm) / v_mm;
  return blur_mm / (pixel_pitch_um * 1e-3);
}

}  // namespace psfcam::optics
