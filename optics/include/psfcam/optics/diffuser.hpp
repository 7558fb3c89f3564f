#pragma once
// Diffuser geometry and diffusion kernels for depth from diffusion (thesis ch. 5).
//
// Set-up (fig. 5.2, 5.4): a diffuser parallel to the sensor at distance U from the pinhole / lens
// centre; a scene point at distance Z behind the diffuser; field angle α of the point; V the
// lens–sensor distance; magnification m = V / (Z + U).
//
// Angle conventions (the thesis's): for a pillbox diffuser θ is the half-angle of the scatter cone
// and the kernel size r is the pillbox radius; for a Gaussian diffuser θ is the standard deviation
// of the scatter angle and r the kernel's standard deviation. Vendors often rate Gaussian diffusers
// by their full width at half maximum: θ_std = FWHM / 2.3548 (parse_diffuser accepts both).
//
// Pure math, no I/O. Lengths in mm unless the name says px; angles in radians unless it says deg.

#include <opencv2/core.hpp>
#include <string>

namespace psfcam::optics {

enum class DiffuserProfile { kPillbox, kGaussian };

std::string to_string(DiffuserProfile profile);
// "pillbox" or "gaussian"; throws std::invalid_argument naming `field` otherwise.
DiffuserProfile parse_diffuser_profile(const std::string& text, const std::string& field = "diffuser");

struct Diffuser {
  DiffuserProfile profile = DiffuserProfile::kGaussian;
  // θ: pillbox half-angle, or standard deviation of the Gaussian scatter angle (radians).
  double angle_rad = 0.0;
};

// FWHM of a Gaussian over its standard deviation, 2·sqrt(2·ln 2).
inline constexpr double kGaussianFwhmPerStd = 2.3548200450309493;

// Parses a diffuser named on a command line or in a profile:
//   "gaussian:20deg"      θ_std = 20°          "gaussian:fwhm=47deg"  θ_std = 47° / 2.3548
//   "pillbox:5deg"        half-angle 5°        "gaussian:std=20deg"   explicit form of the first
//   "gaussian:0.35rad"    radians are accepted wherever "deg" is.
// FWHM is only meaningful for a Gaussian. Throws std::invalid_argument naming `field` and what was
// expected. The angle must lie in (0°, 80°).
Diffuser parse_diffuser(const std::string& spec, const std::string& field = "diffuser");
// Inverse of parse_diffuser in its canonical form ("gaussian:20deg").
std::string to_string(const Diffuser& diffuser);

// Where the camera is relative to the diffuser, and how the sensor samples the image.
struct DiffuserCamera {
  double diffuser_distance_mm = 0.0;  // U: lens (pinhole) centre to diffuser plane
  double lens_sensor_mm = 0.0;        // V
  double pixel_pitch_mm = 0.0;
  // Principal point (optical axis on the sensor), pixel coordinates with (0,0) the centre of the
  // top-left pixel. Image centre when not calibrated: ((w−1)/2, (h−1)/2).
  double principal_x_px = 0.0;
  double principal_y_px = 0.0;
};

// Throws std::invalid_argument naming the field when a length is not positive and finite.
void validate(const DiffuserCamera& camera);

// Field angle of pixel (x, y): tan α = (distance from the principal point on the sensor) / V.
double field_angle_rad(const DiffuserCamera& camera, double x_px, double y_px);
// cos²α for every pixel of an image of `size` (CV_32FC1), the factor eq 5.2–5.4 need per pixel.
cv::Mat field_angle_cos2_map(const DiffuserCamera& camera, cv::Size size);

// eq 5.2: diffusion size AB on the diffuser plane, AB = 2·tanθ / (cos²α·(1/U + 1/Z)).
double diffusion_size_on_diffuser_mm(double angle_rad, double diffuser_distance_mm, double depth_mm,
                                     double field_angle_rad = 0.0);
// eq 5.3: kernel size on the sensor, r = m·Z·tanθ / cos²α with m = V / (Z + U). Z = 0 gives 0.
double diffusion_radius_sensor_mm(double angle_rad, double diffuser_distance_mm, double depth_mm,
                                  double lens_sensor_mm, double field_angle_rad = 0.0);
// eq 5.4, the equi-diffusion surface: the depth whose kernel has sensor size r,
// Z = r·U·cos²α / (V·tanθ − r·cos²α). NaN when r ≥ V·tanθ/cos²α (no finite depth diffuses that
// much) or r < 0.
double depth_from_diffusion_radius_mm(double angle_rad, double diffuser_distance_mm, double radius_mm,
                                      double lens_sensor_mm, double field_angle_rad = 0.0);

// The same two relations in pixels for a camera (r_px = r_mm / pitch).
double diffusion_size_px(const Diffuser& diffuser, const DiffuserCamera& camera, double depth_mm,
                         double field_angle_rad = 0.0);
double depth_from_diffusion_size_mm(const Diffuser& diffuser, const DiffuserCamera& camera, double size_px,
                                    double field_angle_rad = 0.0);
// Per-pixel depth (CV_32FC1, mm behind the diffuser) from a diffusion-size map in px (eq 5.4 with α
// from each pixel's position). NaN where the size is NaN or beyond the asymptote.
cv::Mat depth_map_from_diffusion_sizes(const Diffuser& diffuser, const DiffuserCamera& camera,
                                       const cv::Mat& size_px);

// eq 5.10: virtual aperture A'B' = 2·tanθ·U / cos²α — the lens a DFD system would need for the same
// diffusion (5° pillbox at 1 m ≈ 175 mm).
double virtual_aperture_mm(double angle_rad, double diffuser_distance_mm, double field_angle_rad = 0.0);

// Depth sensitivity on the sensor (mm of kernel diameter per mm of depth), §5.4.2:
// DFDiff S ≈ m·2·tanθ (the virtual aperture in the DFD formula), DFD S ≈ m·D/U (eq 5.1).
double dfdiff_depth_sensitivity(double angle_rad, double magnification);
double dfd_depth_sensitivity(double aperture_mm, double magnification, double object_distance_mm);

// Table 5.1: what a DFD lens and a DFDiff diffuser need for a wanted depth precision.
struct DfdiffDesignRequest {
  double fov_width_mm = 0.0;  // object size the view must cover
  double fov_height_mm = 0.0;
  double object_distance_mm = 0.0;   // U
  double precision_px_per_mm = 0.0;  // wanted sensitivity S (pixels of blur per mm of depth)
  double sensor_width_mm = 22.5;     // thesis: Canon EOS 20D, 22.5 × 15 mm, 8 µm pixels
  double sensor_height_mm = 15.0;
  double pixel_pitch_mm = 0.008;
};
struct DfdiffDesign {
  double magnification = 0.0;            // m = sensor / FOV (the tighter of the two axes)
  double efl_mm = 0.0;                   // m·U, as the thesis sizes its lenses (V ≈ EFL)
  double dfd_aperture_mm = 0.0;          // D = S·pitch·U / m   (from S = m·D/U)
  double dfd_f_number = 0.0;             // EFL / D
  double dfdiff_angle_rad = 0.0;         // θ = atan(S·pitch / (2·m))   (from S = m·2·tanθ)
  double dfdiff_virtual_f_number = 0.0;  // EFL / A'B' (eq 5.10 at α = 0)
};
// Throws std::invalid_argument naming the field for a non-positive input.
DfdiffDesign design_dfdiff(const DfdiffDesignRequest& request);

// Diffusion kernels on the pixel grid, energy 1, odd square size centred on the middle pixel.
// Area-correct sampling: each pixel holds the integral of the continuous kernel over that pixel's
// square, so a kernel much smaller than a pixel tends to a delta and energy is exact at any size.
// Pillbox of radius r (exact disk/square overlap areas).
cv::Mat pillbox_kernel(double radius_px);
// Gaussian of standard deviation σ (pixel-integrated, separable, truncated at ±(4σ + 1) px).
cv::Mat gaussian_kernel(double std_px);
// The 1-D factor of gaussian_kernel (a row vector, energy 1): gaussian_kernel = kᵀ·k.
cv::Mat gaussian_kernel_1d(double std_px);
// The kernel of a diffuser of `profile` at size r (pillbox radius or Gaussian std).
cv::Mat diffusion_kernel(DiffuserProfile profile, double size_px);
// Half width (px) of diffusion_kernel's support for that size.
int diffusion_kernel_half_width(DiffuserProfile profile, double size_px);

// Prop. 5.2.2: the PSF of a lens camera with a diffuser is K = L ⊗ D (full linear convolution,
// size L + D − 1; both CV_32FC1 or CV_64FC1, odd sizes keep the centre on the middle pixel).
cv::Mat defocus_diffusion_psf(const cv::Mat& defocus_psf, const cv::Mat& diffusion_psf);

}  // namespace psfcam::optics
