#include "psfcam/sim/rig_model.hpp"

#include <algorithm>
#include <cmath>

#include "psfcam/optics/diffuser.hpp"

namespace psfcam::sim {
namespace {

const nlohmann::json& section(const nlohmann::json& rig, const char* name) {
  static const nlohmann::json empty = nlohmann::json::object();
  if (!rig.is_object()) throw SimError("rig", "expected a JSON object (a rig profile)");
  if (!rig.contains(name)) return empty;
  if (!rig[name].is_object()) throw SimError(name, "expected an object");
  return rig[name];
}

double positive(const nlohmann::json& sec, const std::string& prefix, const char* key, double fallback) {
  if (!sec.contains(key)) return fallback;
  if (!sec[key].is_number()) throw SimError(prefix + "." + key, "expected a number");
  const double v = sec[key].get<double>();
  if (!(v > 0.0) || !std::isfinite(v)) throw SimError(prefix + "." + key, "expected a finite number > 0");
  return v;
}

double number(const nlohmann::json& sec, const std::string& prefix, const char* key, double fallback) {
  if (!sec.contains(key)) return fallback;
  if (!sec[key].is_number()) throw SimError(prefix + "." + key, "expected a number");
  return sec[key].get<double>();
}

}  // namespace

RigOptics rig_optics_from_json(const nlohmann::json& rig) {
  RigOptics o;
  const auto& optics = section(rig, "optics");
  o.focal_length_mm = positive(optics, "optics", "focal_length_mm", o.focal_length_mm);
  o.f_number = positive(optics, "optics", "f_number", o.f_number);
  o.pixel_pitch_um = positive(optics, "optics", "pixel_pitch_um", o.pixel_pitch_um);
  o.coc_px = positive(optics, "optics", "coc_px", o.coc_px);
  o.width = static_cast<int>(positive(optics, "optics", "width", o.width));
  o.height = static_cast<int>(positive(optics, "optics", "height", o.height));
  o.bit_depth = static_cast<int>(positive(optics, "optics", "bit_depth", o.bit_depth));
  if (o.bit_depth > 16) throw SimError("optics.bit_depth", "expected 1..16 bits");
  o.breathing_per_mm = number(optics, "optics", "breathing_per_mm", 0.0);
  if (optics.contains("aberration")) {
    const auto& ab = optics["aberration"];
    if (!ab.is_object())
      throw SimError("optics.aberration", "expected an object {coma_px, coma_angle_deg, blur_px}");
    for (const auto& [key, value] : ab.items())
      if (key != "coma_px" && key != "coma_angle_deg" && key != "blur_px")
        throw SimError("optics.aberration." + key,
                       "unknown field (expected coma_px, coma_angle_deg, blur_px)");
    o.aberration_coma_px = number(ab, "optics.aberration", "coma_px", 0.0);
    o.aberration_coma_angle_deg = number(ab, "optics.aberration", "coma_angle_deg", 0.0);
    o.aberration_blur_px = number(ab, "optics.aberration", "blur_px", 0.0);
    if (!(o.aberration_coma_px >= 0.0 && o.aberration_coma_px <= 64.0))
      throw SimError("optics.aberration.coma_px", "expected 0..64 px");
    if (!(o.aberration_blur_px >= 0.0 && o.aberration_blur_px <= 16.0))
      throw SimError("optics.aberration.blur_px", "expected 0..16 px");
    if (!std::isfinite(o.aberration_coma_angle_deg))
      throw SimError("optics.aberration.coma_angle_deg", "expected a finite angle");
  }

  const auto& focus = section(rig, "focus");
  const std::string mech = focus.value("mechanism", std::string("sensor"));
  if (mech == "sensor")
    o.mechanism = FocusMechanism::sensor;
  else if (mech == "lens")
    o.mechanism = FocusMechanism::lens;
  else
    throw SimError("focus.mechanism", "expected \"sensor\" or \"lens\", got \"" + mech + "\"");
  o.lens_sensor_mm_at_zero = positive(focus, "focus", "lens_sensor_mm_at_zero", o.focal_length_mm);
  o.mm_per_unit = positive(focus, "focus", "mm_per_unit", 1.0);

  const auto& devices = section(rig, "devices");
  if (devices.contains("focus") && devices["focus"].is_object()) {
    o.focus_min_mm = number(devices["focus"], "devices.focus", "min_mm", o.focus_min_mm);
    o.focus_max_mm = number(devices["focus"], "devices.focus", "max_mm", o.focus_max_mm);
  }
  if (devices.contains("camera") && devices["camera"].is_object())
    o.frame_rate_hz = positive(devices["camera"], "devices.camera", "max_frame_rate_hz", o.frame_rate_hz);
  if (devices.contains("aperture") && devices["aperture"].is_object()) {
    o.lcos_fill_factor = positive(devices["aperture"], "devices.aperture", "fill_factor", 1.0);
    o.lcos_contrast = positive(devices["aperture"], "devices.aperture", "contrast", o.lcos_contrast);
    if (o.lcos_fill_factor > 1.0)
      throw SimError("devices.aperture.fill_factor", "expected a fraction in (0, 1]");
  }

  if (rig.contains("diffuser")) {
    const auto& d = section(rig, "diffuser");
    o.has_diffuser = true;
    const std::string profile = d.value("profile", std::string("gaussian"));
    if (profile == "gaussian")
      o.diffuser_profile = DiffuserProfile::gaussian;
    else if (profile == "pillbox")
      o.diffuser_profile = DiffuserProfile::pillbox;
    else
      throw SimError("diffuser.profile", "expected \"gaussian\" or \"pillbox\", got \"" + profile + "\"");
    o.diffuser_angle_deg = positive(d, "diffuser", "angle_deg", 5.0);
    if (d.contains("fwhm_deg")) {
      if (o.diffuser_profile != DiffuserProfile::gaussian)
        throw SimError("diffuser.fwhm_deg", "FWHM is only defined for a gaussian diffuser");
      o.diffuser_angle_deg = positive(d, "diffuser", "fwhm_deg", 1.0) / optics::kGaussianFwhmPerStd;
    }
    if (o.diffuser_angle_deg >= 89.0)
      throw SimError("diffuser.angle_deg", "expected an angle below 89 degrees");
    o.diffuser_distance_mm = positive(d, "diffuser", "distance_mm", 500.0);
  }
  return o;
}

SensorModel sensor_model_from_json(const nlohmann::json& rig) {
  SensorModel s;
  const auto& sensor = section(rig, "sensor");
  s.full_well_e = positive(sensor, "sensor", "full_well_e", s.full_well_e);
  s.read_noise_e = number(sensor, "sensor", "read_noise_e", s.read_noise_e);
  if (s.read_noise_e < 0) throw SimError("sensor.read_noise_e", "expected a number >= 0");
  s.black_level_dn = number(sensor, "sensor", "black_level_dn", 0.0);
  s.bit_depth = rig_optics_from_json(rig).bit_depth;
  if (sensor.contains("noise_calibration")) {
    if (!sensor["noise_calibration"].is_array())
      throw SimError("sensor.noise_calibration", "expected an array");
    for (const auto& p : sensor["noise_calibration"]) {
      if (!p.is_object() || !p.contains("gain_db") || !p.contains("sigma"))
        throw SimError("sensor.noise_calibration", "expected entries {\"gain_db\": .., \"sigma\": ..}");
      s.noise_calibration.push_back({p["gain_db"].get<double>(), p["sigma"].get<double>()});
    }
    std::sort(s.noise_calibration.begin(), s.noise_calibration.end(),
              [](const auto& a, const auto& b) { return a.gain_db < b.gain_db; });
  }
  return s;
}

double SensorModel::dn_per_electron(double gain_db) const {
  return max_dn() / full_well_e * std::pow(10.0, gain_db / 20.0);
}

double SensorModel::calibrated_sigma(double gain_db) const {
  if (noise_calibration.empty()) return 0.0;
  if (gain_db <= noise_calibration.front().gain_db) return noise_calibration.front().sigma;
  if (gain_db >= noise_calibration.back().gain_db) return noise_calibration.back().sigma;
  for (std::size_t i = 1; i < noise_calibration.size(); ++i) {
    const auto& a = noise_calibration[i - 1];
    const auto& b = noise_calibration[i];
    if (gain_db <= b.gain_db) {
      const double t = (gain_db - a.gain_db) / std::max(1e-12, b.gain_db - a.gain_db);
      return a.sigma + t * (b.sigma - a.sigma);
    }
  }
  return noise_calibration.back().sigma;
}

double image_distance_mm(double focal_length_mm, double depth_mm) {
  if (!(depth_mm > focal_length_mm)) throw SimError("depth_mm", "object must lie beyond the focal length");
  if (std::isinf(depth_mm)) return focal_length_mm;
  return 1.0 / (1.0 / focal_length_mm - 1.0 / depth_mm);
}

double in_focus_depth_mm(double focal_length_mm, double lens_sensor_mm) {
  if (lens_sensor_mm <= focal_length_mm) return std::numeric_limits<double>::infinity();
  return 1.0 / (1.0 / focal_length_mm - 1.0 / lens_sensor_mm);
}

double signed_blur_px(const RigOptics& o, double position_mm, double depth_mm) {
  const double u = o.lens_sensor_mm(position_mm);
  double z = depth_mm;
  if (o.mechanism == FocusMechanism::lens) z -= (u - o.lens_sensor_mm_at_zero);
  const double v = image_distance_mm(o.focal_length_mm, z);
  return o.aperture_mm() * (u - v) / v / o.pixel_pitch_mm();
}

}  // namespace psfcam::sim
