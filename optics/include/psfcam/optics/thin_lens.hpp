#pragma once

// Thin-lens geometry of a focusing camera (thesis ch. 2 and 6).
//
// Units: focal length, lens–sensor distance and circle of confusion in millimetres; object distances
// in metres unless the name says otherwise; pixel pitch in micrometres; reciprocal distances in
// dioptres (1/m). Object distances may be +infinity. Blur sizes are signed (see blur_diameter_px).
// Every function throws std::invalid_argument naming the parameter for nonsensical input.

namespace psfcam::optics {

// Sharp-image distance behind the lens for an object at object_distance_mm (thin lens
// 1/f = 1/u + 1/z). Object at +inf -> f. Throws when the object is not beyond the focal length.
double image_distance_mm(double focal_length_mm, double object_distance_mm);

// Object distance that is in focus with the sensor at lens_sensor_mm; +inf when lens_sensor_mm <= f.
double focus_distance_m(double focal_length_mm, double lens_sensor_mm);

// Lens–sensor distance that focuses object_distance_m (object at +inf -> f). Same as
// image_distance_mm but with the object distance in metres.
double lens_sensor_for_focus_mm(double focal_length_mm, double object_distance_m);

// Hyperfocal distance f²/(N·c) (thesis ch. 2, after eq 2.2; the exact thin-lens value is f²/(N·c) + f).
double hyperfocal_distance_m(double focal_length_mm, double f_number, double coc_mm);

// Depth of field 2Ncf²z² / (f⁴ − N²c²z²) (eq 2.2); +inf at or beyond the hyperfocal
// distance. An approximation that drops f against z; dof_limits_m gives the exact limits.
double depth_of_field_m(double focal_length_mm, double f_number, double coc_mm, double object_distance_m);

// Exact thin-lens near/far limits of the depth of field: the object distances whose blur diameter
// equals coc_mm when object_distance_m is in focus. far_m is +inf at or beyond the exact hyperfocal.
struct DofLimits {
  double near_m = 0;
  double far_m = 0;
};
DofLimits dof_limits_m(double focal_length_mm, double f_number, double coc_mm, double object_distance_m);

// Depth of field in the reciprocal domain for the sensor at lens_sensor_mm (eq 6.3–6.4):
//   ẑ1 = ẑ + û·c/A (near limit), ẑ2 = ẑ − û·c/A (far limit), width 2·û·c/A,
// with ẑ = 1/f − 1/u the in-focus object's reciprocal distance and A = f/N the aperture diameter.
// These are exact for the thin lens. far_diopter may be negative: then the DOF reaches infinity.
struct ReciprocalDof {
  double focus_diopter = 0;  // ẑ
  double near_diopter = 0;   // ẑ1 (larger dioptre = nearer)
  double far_diopter = 0;    // ẑ2
  double width_diopter() const { return near_diopter - far_diopter; }
  // Limits as distances. far_m() is +inf when the far limit reaches or passes infinity (a far
  // dioptre within 1e-9 of the width from zero counts as zero, absorbing rounding at the hyperfocal).
  double near_m() const;
  double far_m() const;
};
ReciprocalDof reciprocal_dof(double focal_length_mm, double f_number, double coc_mm, double lens_sensor_mm);

// Reciprocal DOF half-width û·c/A in dioptres (eq 6.3).
double reciprocal_dof_half_width_diopter(double focal_length_mm, double f_number, double coc_mm,
                                         double lens_sensor_mm);

// Signed geometric blur diameter in pixels for a point at object_distance_m with the sensor at
// lens_sensor_mm: b = A·(s − v)/v / pitch, v the point's sharp-image distance (docs/methods.md §1).
// Positive for points behind the focal plane (farther than the in-focus distance; the aperture
// pattern appears rotated 180°), negative in front.
double blur_diameter_px(double focal_length_mm, double f_number, double pixel_pitch_um, double lens_sensor_mm,
                        double object_distance_m);

}  // namespace psfcam::optics
