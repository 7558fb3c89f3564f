#pragma once
// The parts of a rig profile (config/rigs/*.json) the simulator needs, read and validated once.
// Units: millimetres for lengths on the optical axis, micrometres for the pixel pitch, degrees for
// diffuser angles. Every reader throws SimError naming the offending field.

#include <limits>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>
#include <vector>

namespace psfcam::sim {

// Bad input to the simulator: `field` names the rig/scene/parameter key that was wrong.
class SimError : public std::invalid_argument {
 public:
  SimError(const std::string& field, const std::string& message)
      : std::invalid_argument(field + ": " + message), field_(field) {}
  const std::string& field() const { return field_; }

 private:
  std::string field_;
};

enum class FocusMechanism { sensor, lens };
enum class DiffuserProfile { gaussian, pillbox };

struct RigOptics {
  double focal_length_mm = 50.0;
  double f_number = 2.0;
  double pixel_pitch_um = 10.0;
  double coc_px = 1.0;
  int width = 1280;
  int height = 1024;
  int bit_depth = 12;
  // Relative image scale change per mm of actuator travel (focus breathing); 0 = none.
  double breathing_per_mm = 0.0;
  FocusMechanism mechanism = FocusMechanism::sensor;
  double lens_sensor_mm_at_zero = 50.0;
  double mm_per_unit = 1.0;
  double focus_min_mm = -std::numeric_limits<double>::infinity();
  double focus_max_mm = std::numeric_limits<double>::infinity();
  double frame_rate_hz = 30.0;
  // LCoS (devices.aperture): transmittance = fill·(p + (1-p)/contrast).
  double lcos_fill_factor = 1.0;
  double lcos_contrast = std::numeric_limits<double>::infinity();
  // Diffuser ("diffuser" section); has_diffuser false when the rig has none.
  bool has_diffuser = false;
  DiffuserProfile diffuser_profile = DiffuserProfile::gaussian;
  double diffuser_angle_deg = 0.0;    // θ: std of the scatter angle (gaussian) or half-angle (pillbox)
  double diffuser_distance_mm = 0.0;  // U: lens to diffuser
  // Lens aberration ("optics.aberration"): a depth-independent PSF L convolved with every frame
  // (PSF = L ⊗ defocus ⊗ diffusion, prop. 5.2.2). A coma-like flare of coma_px pixels in the
  // direction coma_angle_deg (0 = +x, counter-clockwise on screen = towards −y), fading linearly,
  // on a Gaussian core of std blur_px. All 0 = an ideal lens.
  double aberration_coma_px = 0.0;
  double aberration_coma_angle_deg = 0.0;
  double aberration_blur_px = 0.0;
  bool has_aberration() const { return aberration_coma_px > 0.0 || aberration_blur_px > 0.0; }

  double aperture_mm() const { return focal_length_mm / f_number; }
  double pixel_pitch_mm() const { return pixel_pitch_um * 1e-3; }
  // Lens–sensor distance u for an actuator position (rig "focus" section).
  double lens_sensor_mm(double position_mm) const {
    return lens_sensor_mm_at_zero + mm_per_unit * position_mm;
  }
  // Actuator position that puts the lens–sensor distance at u.
  double position_for_lens_sensor_mm(double u_mm) const {
    return (u_mm - lens_sensor_mm_at_zero) / mm_per_unit;
  }
};

struct NoiseCalibrationPoint {
  double gain_db = 0.0;
  double sigma = 0.0;  // noise std as a fraction of full scale
};

struct SensorModel {
  double full_well_e = 10000.0;
  double read_noise_e = 3.0;
  double black_level_dn = 0.0;
  int bit_depth = 12;
  std::vector<NoiseCalibrationPoint> noise_calibration;

  double max_dn() const { return static_cast<double>((1 << bit_depth) - 1); }
  // Conversion gain in DN per electron: at 0 dB the full well spans the ADC range.
  double dn_per_electron(double gain_db) const;
  // σ (fraction of full scale) from the rig's noise_calibration table, linear in gain_db between
  // points and clamped at the ends; 0 when the table is empty.
  double calibrated_sigma(double gain_db) const;
};

RigOptics rig_optics_from_json(const nlohmann::json& rig);
SensorModel sensor_model_from_json(const nlohmann::json& rig);

// Sharp-image distance v behind the lens for an object at depth_mm (1/f = 1/u + 1/z).
double image_distance_mm(double focal_length_mm, double depth_mm);
// Object distance (mm from the lens) in focus with the sensor at lens_sensor_mm; +inf when u <= f.
double in_focus_depth_mm(double focal_length_mm, double lens_sensor_mm);

// Signed geometric blur diameter in pixels of a point at depth_mm (measured from the lens at actuator
// position 0) with the actuator at position_mm: b = A·(u − v)/v / pitch (docs/methods.md §1), positive
// behind the focal plane. For a moving lens the object distance shrinks by the lens travel.
double signed_blur_px(const RigOptics& optics, double position_mm, double depth_mm);

}  // namespace psfcam::sim
