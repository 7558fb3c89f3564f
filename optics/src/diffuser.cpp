#include "psfcam/optics/diffuser.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <limits>
#include <numbers>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <stdexcept>
#include <vector>

#include "psfcam/optics/psf.hpp"

namespace psfcam::optics {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kDegPerRad = 180.0 / std::numbers::pi;

std::string lower(std::string s) {
  for (char& c : s) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return s;
}

std::string trim(const std::string& s) {
  const auto b = s.find_first_not_of(" \t");
  if (b == std::string::npos) return {};
  const auto e = s.find_last_not_of(" \t");
  return s.substr(b, e - b + 1);
}

void require_positive(double value, const char* field) {
  if (!(value > 0.0) || !std::isfinite(value)) {
    std::ostringstream msg;
    msg << field << " must be a positive finite number (got " << value << ")";
    throw std::invalid_argument(msg.str());
  }
}

// "20deg", "20°", "20", "0.35rad" → radians.
double parse_angle(const std::string& text, const std::string& field, const std::string& spec) {
  std::string t = trim(text);
  double scale = 1.0 / kDegPerRad;
  auto strip = [&t](const std::string& suffix) {
    if (t.size() >= suffix.size() && t.compare(t.size() - suffix.size(), suffix.size(), suffix) == 0) {
      t = trim(t.substr(0, t.size() - suffix.size()));
      return true;
    }
    return false;
  };
  if (strip("rad")) {
    scale = 1.0;
  } else if (!strip("deg")) {
    strip("\xC2\xB0");  // °
  }
  std::size_t used = 0;
  double value = 0.0;
  try {
    value = std::stod(t, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  if (used == 0 || used != t.size() || !std::isfinite(value)) {
    throw std::invalid_argument(field + ": cannot read an angle in '" + spec +
                                "' (expected e.g. gaussian:20deg, gaussian:fwhm=47deg, pillbox:5deg)");
  }
  return value * scale;
}

double cos2(double alpha) {
  const double c = std::cos(alpha);
  return c * c;
}

}  // namespace

std::string to_string(DiffuserProfile profile) {
  return profile == DiffuserProfile::kPillbox ? "pillbox" : "gaussian";
}

DiffuserProfile parse_diffuser_profile(const std::string& text, const std::string& field) {
  const std::string t = lower(trim(text));
  if (t == "pillbox") return DiffuserProfile::kPillbox;
  if (t == "gaussian") return DiffuserProfile::kGaussian;
  throw std::invalid_argument(field + ": unknown diffuser profile '" + text +
                              "' (expected pillbox or gaussian)");
}

Diffuser parse_diffuser(const std::string& spec, const std::string& field) {
  const auto colon = spec.find(':');
  if (colon == std::string::npos) {
    throw std::invalid_argument(field + ": '" + spec +
                                "' has no angle (expected PROFILE:ANGLE, e.g. gaussian:20deg, "
                                "gaussian:fwhm=47deg, pillbox:5deg)");
  }
  Diffuser d;
  d.profile = parse_diffuser_profile(spec.substr(0, colon), field);
  std::string rest = lower(trim(spec.substr(colon + 1)));
  bool fwhm = false;
  if (const auto eq = rest.find('='); eq != std::string::npos) {
    const std::string key = trim(rest.substr(0, eq));
    if (key == "fwhm") {
      fwhm = true;
    } else if (key != "std" && key != "half" && key != "angle") {
      throw std::invalid_argument(field + ": unknown angle kind '" + key + "' in '" + spec +
                                  "' (expected fwhm=, std= or a bare angle)");
    }
    rest = rest.substr(eq + 1);
  }
  double angle = parse_angle(rest, field, spec);
  if (fwhm) {
    if (d.profile != DiffuserProfile::kGaussian) {
      throw std::invalid_argument(field + ": fwhm= is only defined for a gaussian diffuser ('" + spec + "')");
    }
    angle /= kGaussianFwhmPerStd;
  }
  if (!(angle > 0.0) || angle >= 80.0 / kDegPerRad) {
    throw std::invalid_argument(field + ": diffusion angle in '" + spec + "' must lie in (0, 80) degrees");
  }
  d.angle_rad = angle;
  return d;
}

std::string to_string(const Diffuser& diffuser) {
  std::ostringstream s;
  s << to_string(diffuser.profile) << ':' << diffuser.angle_rad * kDegPerRad << "deg";
  return s.str();
}

void validate(const DiffuserCamera& camera) {
  require_positive(camera.diffuser_distance_mm, "diffuser_distance_mm");
  require_positive(camera.lens_sensor_mm, "lens_sensor_mm");
  require_positive(camera.pixel_pitch_mm, "pixel_pitch_mm");
  if (!std::isfinite(camera.principal_x_px) || !std::isfinite(camera.principal_y_px)) {
    throw std::invalid_argument("principal point must be finite");
  }
}

double field_angle_rad(const DiffuserCamera& camera, double x_px, double y_px) {
  const double dx = (x_px - camera.principal_x_px) * camera.pixel_pitch_mm;
  const double dy = (y_px - camera.principal_y_px) * camera.pixel_pitch_mm;
  return std::atan(std::hypot(dx, dy) / camera.lens_sensor_mm);
}

cv::Mat field_angle_cos2_map(const DiffuserCamera& camera, cv::Size size) {
  cv::Mat out(size, CV_32FC1);
  const double k = camera.pixel_pitch_mm / camera.lens_sensor_mm;
  for (int y = 0; y < size.height; ++y) {
    auto* row = out.ptr<float>(y);
    const double ty = (y - camera.principal_y_px) * k;
    for (int x = 0; x < size.width; ++x) {
      const double tx = (x - camera.principal_x_px) * k;
      // cos²α = 1 / (1 + tan²α)
      row[x] = static_cast<float>(1.0 / (1.0 + tx * tx + ty * ty));
    }
  }
  return out;
}

double diffusion_size_on_diffuser_mm(double angle_rad, double diffuser_distance_mm, double depth_mm,
                                     double field_angle) {
  if (depth_mm <= 0.0) return 0.0;
  // eq 5.2
  return 2.0 * std::tan(angle_rad) / (cos2(field_angle) * (1.0 / diffuser_distance_mm + 1.0 / depth_mm));
}

double diffusion_radius_sensor_mm(double angle_rad, double diffuser_distance_mm, double depth_mm,
                                  double lens_sensor_mm, double field_angle) {
  if (depth_mm <= 0.0) return 0.0;
  const double m = lens_sensor_mm / (depth_mm + diffuser_distance_mm);
  // eq 5.3
  return m * depth_mm * std::tan(angle_rad) / cos2(field_angle);
}

double depth_from_diffusion_radius_mm(double angle_rad, double diffuser_distance_mm, double radius_mm,
                                      double lens_sensor_mm, double field_angle) {
  if (!(radius_mm >= 0.0)) return kNaN;
  const double c2 = cos2(field_angle);
  // At and beyond the asymptote r = V·tanθ/cos²α no depth exists. Compared as radii, not by the
  // sign of the denominator: where the compiler fuses V·tanθ − r·cos²α into one multiply-add
  // (GCC does on arm64), the denominator at the asymptote is the product's rounding error, not 0.
  if (!(radius_mm < lens_sensor_mm * std::tan(angle_rad) / c2)) return kNaN;
  const double denom = lens_sensor_mm * std::tan(angle_rad) - radius_mm * c2;
  if (!(denom > 0.0)) return kNaN;
  // eq 5.4
  return radius_mm * diffuser_distance_mm * c2 / denom;
}

double diffusion_size_px(const Diffuser& diffuser, const DiffuserCamera& camera, double depth_mm,
                         double field_angle) {
  return diffusion_radius_sensor_mm(diffuser.angle_rad, camera.diffuser_distance_mm, depth_mm,
                                    camera.lens_sensor_mm, field_angle) /
         camera.pixel_pitch_mm;
}

double depth_from_diffusion_size_mm(const Diffuser& diffuser, const DiffuserCamera& camera, double size_px,
                                    double field_angle) {
  return depth_from_diffusion_radius_mm(diffuser.angle_rad, camera.diffuser_distance_mm,
                                        size_px * camera.pixel_pitch_mm, camera.lens_sensor_mm, field_angle);
}

cv::Mat depth_map_from_diffusion_sizes(const Diffuser& diffuser, const DiffuserCamera& camera,
                                       const cv::Mat& size_px) {
  CV_Assert(size_px.type() == CV_32FC1);
  const cv::Mat c2 = field_angle_cos2_map(camera, size_px.size());
  cv::Mat depth(size_px.size(), CV_32FC1);
  const double v_tan = camera.lens_sensor_mm * std::tan(diffuser.angle_rad);
  const double u = camera.diffuser_distance_mm;
  const double pitch = camera.pixel_pitch_mm;
  for (int y = 0; y < size_px.rows; ++y) {
    const auto* s = size_px.ptr<float>(y);
    const auto* c = c2.ptr<float>(y);
    auto* z = depth.ptr<float>(y);
    for (int x = 0; x < size_px.cols; ++x) {
      const double r = static_cast<double>(s[x]) * pitch;
      const double denom = v_tan - r * c[x];
      // eq 5.4 per pixel; NaN for unknown sizes and beyond the asymptote
      z[x] = (r >= 0.0 && denom > 0.0) ? static_cast<float>(r * u * c[x] / denom)
                                       : std::numeric_limits<float>::quiet_NaN();
    }
  }
  return depth;
}

double virtual_aperture_mm(double angle_rad, double diffuser_distance_mm, double field_angle) {
  // eq 5.10
  return 2.0 * std::tan(angle_rad) * diffuser_distance_mm / cos2(field_angle);
}

double dfdiff_depth_sensitivity(double angle_rad, double magnification) {
  return magnification * 2.0 * std::tan(angle_rad);
}

double dfd_depth_sensitivity(double aperture_mm, double magnification, double object_distance_mm) {
  // eq 5.1
  return magnification * aperture_mm / object_distance_mm;
}

DfdiffDesign design_dfdiff(const DfdiffDesignRequest& r) {
  require_positive(r.fov_width_mm, "fov width (mm)");
  require_positive(r.fov_height_mm, "fov height (mm)");
  require_positive(r.object_distance_mm, "object distance (mm)");
  require_positive(r.precision_px_per_mm, "precision (px/mm)");
  require_positive(r.sensor_width_mm, "sensor width (mm)");
  require_positive(r.sensor_height_mm, "sensor height (mm)");
  require_positive(r.pixel_pitch_mm, "pixel pitch (mm)");
  DfdiffDesign d;
  d.magnification = std::min(r.sensor_width_mm / r.fov_width_mm, r.sensor_height_mm / r.fov_height_mm);
  d.efl_mm = d.magnification * r.object_distance_mm;
  const double s_mm_per_mm = r.precision_px_per_mm * r.pixel_pitch_mm;       // sensor mm per mm of depth
  d.dfd_aperture_mm = s_mm_per_mm * r.object_distance_mm / d.magnification;  // S = m·D/U
  d.dfd_f_number = d.efl_mm / d.dfd_aperture_mm;
  d.dfdiff_angle_rad = std::atan(s_mm_per_mm / (2.0 * d.magnification));  // S = m·2·tanθ
  d.dfdiff_virtual_f_number = d.efl_mm / virtual_aperture_mm(d.dfdiff_angle_rad, r.object_distance_mm, 0.0);
  return d;
}

cv::Mat pillbox_kernel(double radius_px) {
  if (!(radius_px >= 0.0) || !std::isfinite(radius_px)) {
    throw std::invalid_argument("pillbox radius must be a finite number ≥ 0");
  }
  // the shared PSF shape (psf.hpp) integrates the disk exactly over each pixel
  return pillbox_psf(2.0 * radius_px);
}

cv::Mat gaussian_kernel_1d(double std_px) {
  if (!(std_px >= 0.0) || !std::isfinite(std_px)) {
    throw std::invalid_argument("gaussian standard deviation must be a finite number ≥ 0");
  }
  const int half = diffusion_kernel_half_width(DiffuserProfile::kGaussian, std_px);
  const int n = 2 * half + 1;
  cv::Mat k(1, n, CV_32FC1, cv::Scalar(0));
  if (std_px < 1e-6) {
    k.at<float>(0, half) = 1.0f;
    return k;
  }
  const double s = std_px * std::numbers::sqrt2;
  std::vector<double> v(static_cast<std::size_t>(n));
  double total = 0.0;
  for (int i = 0; i < n; ++i) {
    const double c = i - half;
    // integral of the Gaussian over the pixel [c − ½, c + ½]
    v[static_cast<std::size_t>(i)] = 0.5 * (std::erf((c + 0.5) / s) - std::erf((c - 0.5) / s));
    total += v[static_cast<std::size_t>(i)];
  }
  for (int i = 0; i < n; ++i) k.at<float>(0, i) = static_cast<float>(v[static_cast<std::size_t>(i)] / total);
  return k;
}

cv::Mat gaussian_kernel(double std_px) {
  const cv::Mat k1 = gaussian_kernel_1d(std_px);
  return cv::Mat(k1.t() * k1);
}

int diffusion_kernel_half_width(DiffuserProfile profile, double size_px) {
  if (profile == DiffuserProfile::kPillbox) return static_cast<int>(std::ceil(size_px + 1.0));
  return static_cast<int>(std::ceil(4.0 * size_px + 1.0));
}

cv::Mat diffusion_kernel(DiffuserProfile profile, double size_px) {
  return profile == DiffuserProfile::kPillbox ? pillbox_kernel(size_px) : gaussian_kernel(size_px);
}

cv::Mat defocus_diffusion_psf(const cv::Mat& defocus_psf, const cv::Mat& diffusion_psf) {
  CV_Assert(!defocus_psf.empty() && !diffusion_psf.empty());
  CV_Assert(defocus_psf.channels() == 1 && diffusion_psf.channels() == 1);
  cv::Mat l;
  cv::Mat d;
  defocus_psf.convertTo(l, CV_64F);
  diffusion_psf.convertTo(d, CV_64F);
  // full linear convolution: zero-pad L by D's size − 1 and correlate with D flipped
  cv::Mat padded;
  cv::copyMakeBorder(l, padded, d.rows - 1, d.rows - 1, d.cols - 1, d.cols - 1, cv::BORDER_CONSTANT, 0);
  cv::Mat flipped;
  cv::flip(d, flipped, -1);
  cv::Mat full;
  cv::filter2D(padded, full, CV_64F, flipped, cv::Point(0, 0), 0.0, cv::BORDER_CONSTANT);
  cv::Mat out = full(cv::Rect(0, 0, l.cols + d.cols - 1, l.rows + d.rows - 1)).clone();
  cv::Mat typed;
  out.convertTo(typed, defocus_psf.depth() == CV_64F ? CV_64F : CV_32F);
  return typed;
}

}  // namespace psfcam::optics
