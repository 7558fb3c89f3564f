#include "psfcam/optics/psf.hpp"

#include <algorithm>
#include <cmath>
#include <complex>
#include <opencv2/core.hpp>
#include <stdexcept>
#include <string>
#include <vector>

namespace psfcam::optics {
namespace {

// A point-sized shape is drawn as a square of this side so the exact-overlap code still applies.
constexpr double kPointSizePx = 1e-9;

void require_finite_nonnegative(double value, const char* name) {
  if (!(value >= 0) || std::isinf(value)) {
    throw std::invalid_argument(std::string(name) + " must be a finite number >= 0, got " +
                                std::to_string(value));
  }
}

void require_finite_offset(cv::Point2d offset_px) {
  if (!std::isfinite(offset_px.x) || !std::isfinite(offset_px.y)) {
    throw std::invalid_argument("offset_px must be finite");
  }
}

// Half-side of the smallest odd kernel whose pixels hold [−extent, extent] around the centre pixel's
// centre (pixel j covers [j − 0.5, j + 0.5] relative to it).
int half_side_for_extent(double extent_px) {
  return std::max(0, static_cast<int>(std::ceil(extent_px - 0.5 - 1e-9)));
}

int kernel_side(int size, double extent_px) {
  if (size == 0) return 2 * half_side_for_extent(extent_px) + 1;
  if (size < 0 || size % 2 == 0) {
    throw std::invalid_argument("size must be 0 (automatic) or an odd positive number, got " +
                                std::to_string(size));
  }
  return size;
}

double max_abs(cv::Point2d p) { return std::max(std::abs(p.x), std::abs(p.y)); }

cv::Mat normalised_to_unit_energy(cv::Mat psf64, const char* what) {
  const double total = cv::sum(psf64)[0];
  if (!(total > 0)) {
    throw std::invalid_argument(std::string(what) +
                                ": no energy falls inside the kernel (size too small for the offset?)");
  }
  cv::Mat psf32;
  psf64.convertTo(psf32, CV_32F, 1.0 / total);
  return psf32;
}

// Overlap lengths between kernel pixels (rows, pixel j covering [j − c − 0.5, j − c + 0.5]) and N equal
// cells covering [start, start + cell·N) (columns): side × N, CV_64F.
cv::Mat overlap_matrix(int side, int cells, double start_px, double cell_px) {
  cv::Mat overlap(side, cells, CV_64F, cv::Scalar(0));
  const int centre = side / 2;
  for (int j = 0; j < side; ++j) {
    const double lo = j - centre - 0.5, hi = j - centre + 0.5;
    auto* row = overlap.ptr<double>(j);
    for (int n = 0; n < cells; ++n) {
      const double cell_lo = start_px + n * cell_px, cell_hi = cell_lo + cell_px;
      row[n] = std::max(0.0, std::min(hi, cell_hi) - std::max(lo, cell_lo));
    }
  }
  return overlap;
}

cv::Mat validated_pattern(const cv::Mat& pattern) {
  if (pattern.empty() || pattern.channels() != 1 || pattern.rows != pattern.cols) {
    throw std::invalid_argument("pattern must be a non-empty square single-channel matrix");
  }
  cv::Mat p64;
  pattern.convertTo(p64, CV_64F);
  double lo = 0, hi = 0;
  cv::minMaxLoc(p64, &lo, &hi);
  if (!(lo >= 0) || !(hi <= 1)) throw std::invalid_argument("pattern values must lie in [0, 1]");
  if (!(hi > 0)) throw std::invalid_argument("pattern must pass some light (all cells are 0)");
  return p64;
}

// Integral of a uniform disc of radius r (centred at the origin) over [0, x] × [0, y], x, y >= 0.
double disc_corner_area(double r, double x, double y) {
  x = std::min(x, r);
  y = std::min(y, r);
  if (x <= 0 || y <= 0) return 0;
  if (x * x + y * y <= r * r) return x * y;
  // Below height y up to X0 = sqrt(r² − y²), under the circle from X0 to x.
  const double x0 = std::sqrt(std::max(0.0, r * r - y * y));
  const auto under_circle = [r](double t) {
    return 0.5 * (t * std::sqrt(std::max(0.0, r * r - t * t)) + r * r * std::asin(t / r));
  };
  return y * x0 + under_circle(x) - under_circle(x0);
}

// Signed corner integral over [0, x] × [0, y] for any signs (the disc is symmetric in both axes).
double disc_signed_corner(double r, double x, double y) {
  const double sign = (x < 0 ? -1.0 : 1.0) * (y < 0 ? -1.0 : 1.0);
  return sign * disc_corner_area(r, std::abs(x), std::abs(y));
}

double disc_rect_area(double r, double x0, double x1, double y0, double y1) {
  return disc_signed_corner(r, x1, y1) - disc_signed_corner(r, x0, y1) - disc_signed_corner(r, x1, y0) +
         disc_signed_corner(r, x0, y0);
}

// Per-pixel integral of a 1-D Gaussian centred at mu (relative to the centre pixel's centre).
std::vector<double> gaussian_pixel_weights(int side, double mu, double std_px) {
  std::vector<double> w(static_cast<std::size_t>(side));
  const int centre = side / 2;
  const double scale = 1.0 / (std::sqrt(2.0) * std_px);
  for (int j = 0; j < side; ++j) {
    const double lo = j - centre - 0.5 - mu, hi = j - centre + 0.5 - mu;
    w[static_cast<std::size_t>(j)] = 0.5 * (std::erf(hi * scale) - std::erf(lo * scale));
  }
  return w;
}

}  // namespace

cv::Mat aperture_psf(const cv::Mat& pattern, double blur_px, cv::Point2d offset_px, int size) {
  if (!std::isfinite(blur_px)) throw std::invalid_argument("blur_px must be finite");
  require_finite_offset(offset_px);
  cv::Mat transmittance = validated_pattern(pattern);
  if (blur_px > 0) cv::flip(transmittance, transmittance, -1);  // behind the focal plane: rotated 180°
  const double frame_px = std::max(std::abs(blur_px), kPointSizePx);
  const int side = kernel_side(size, frame_px / 2 + max_abs(offset_px));
  const int cells = transmittance.rows;
  const double cell_px = frame_px / cells;
  // Rows of the pattern run down the kernel (y), columns across (x): PSF = Oy · T · Oxᵀ, exact.
  const cv::Mat oy = overlap_matrix(side, cells, offset_px.y - frame_px / 2, cell_px);
  const cv::Mat ox = overlap_matrix(side, cells, offset_px.x - frame_px / 2, cell_px);
  cv::Mat psf = oy * transmittance * ox.t();
  return normalised_to_unit_energy(psf, "aperture_psf");
}

cv::Mat pillbox_psf(double diameter_px, cv::Point2d offset_px, int size) {
  require_finite_nonnegative(diameter_px, "diameter_px");
  require_finite_offset(offset_px);
  if (diameter_px < kPointSizePx) return aperture_psf(cv::Mat::ones(1, 1, CV_32F), 0.0, offset_px, size);
  const double r = diameter_px / 2;
  const int side = kernel_side(size, r + max_abs(offset_px));
  const int centre = side / 2;
  cv::Mat psf(side, side, CV_64F);
  for (int i = 0; i < side; ++i) {
    const double y0 = i - centre - 0.5 - offset_px.y;
    for (int j = 0; j < side; ++j) {
      const double x0 = j - centre - 0.5 - offset_px.x;
      psf.at<double>(i, j) = disc_rect_area(r, x0, x0 + 1, y0, y0 + 1);
    }
  }
  return normalised_to_unit_energy(psf, "pillbox_psf");
}

cv::Mat gaussian_psf(double std_px, cv::Point2d offset_px, int size) {
  require_finite_nonnegative(std_px, "std_px");
  require_finite_offset(offset_px);
  if (std_px < kPointSizePx) return aperture_psf(cv::Mat::ones(1, 1, CV_32F), 0.0, offset_px, size);
  const int side = kernel_side(size, 4 * std_px + max_abs(offset_px));
  // The 2-D Gaussian separates, and so does its integral over a pixel square.
  const std::vector<double> wy = gaussian_pixel_weights(side, offset_px.y, std_px);
  const std::vector<double> wx = gaussian_pixel_weights(side, offset_px.x, std_px);
  cv::Mat psf = cv::Mat(wy, true) * cv::Mat(wx, true).t();
  return normalised_to_unit_energy(psf, "gaussian_psf");
}

double airy_diameter_px(const DiffractionOptics& optics) {
  return 2.44 * optics.wavelength_nm * 1e-6 * optics.f_number / (optics.pixel_pitch_um * 1e-3);
}

namespace {

void require_valid_optics(const DiffractionOptics& optics) {
  const auto positive = [](double v, const char* name) {
    if (!(v > 0) || std::isinf(v))
      throw std::invalid_argument(std::string(name) + " must be a positive finite number");
  };
  positive(optics.wavelength_nm, "wavelength_nm");
  positive(optics.focal_length_mm, "focal_length_mm");
  positive(optics.f_number, "f_number");
  positive(optics.lens_sensor_mm, "lens_sensor_mm");
  positive(optics.pixel_pitch_um, "pixel_pitch_um");
  if (optics.supersample < 1) throw std::invalid_argument("supersample must be >= 1");
}

// The sampling of the Fresnel computation: q sensor samples per pixel, a grid × grid DFT, the kernel
// side, and the sample spacings on the sensor (dx_s) and in the pupil (dx_p), all lengths in mm.
struct FresnelGrid {
  double lambda_mm = 0, pitch_mm = 0, aperture_mm = 0, s_mm = 0;
  int q = 0, side = 0, grid = 0;
  double dx_s = 0, dx_p = 0;
};

FresnelGrid fresnel_grid(const DiffractionOptics& optics, double blur_px, cv::Point2d offset_px, int size) {
  FresnelGrid g;
  g.lambda_mm = optics.wavelength_nm * 1e-6;
  g.pitch_mm = optics.pixel_pitch_um * 1e-3;
  g.aperture_mm = optics.focal_length_mm / optics.f_number;
  g.s_mm = optics.lens_sensor_mm;
  // Sensor samples dx_s = pitch/q and pupil samples dx_p obey dx_s·dx_p = λ·s/M. The intensity is the
  // autocorrelation of the pupil, so the pupil may fill at most half the grid: A/dx_p <= M/2, i.e.
  // q >= 2·A·pitch/(λ·s).
  g.q = std::max(optics.supersample,
                 static_cast<int>(std::ceil(2 * g.aperture_mm * g.pitch_mm / (g.lambda_mm * g.s_mm))));
  const double airy_px = airy_diameter_px(optics);
  g.side = kernel_side(size, std::abs(blur_px) / 2 + max_abs(offset_px) + 2 * airy_px + 0.5);
  // Twice the kernel in the sensor window keeps the wrapped-around tails off the kernel.
  g.grid = cv::getOptimalDFTSize(2 * g.side * g.q + 2 * g.q);
  g.dx_s = g.pitch_mm / g.q;
  g.dx_p = g.lambda_mm * g.s_mm / (g.grid * g.dx_s);
  return g;
}

// Pupil intensity transmittance averaged over each pupil sample (exact overlap): grid × grid.
cv::Mat pupil_intensity(const cv::Mat& transmittance, const FresnelGrid& g) {
  const int grid = g.grid;
  const int cells = transmittance.rows;
  const double cell_samples = g.aperture_mm / g.dx_p / cells;
  const int centre = grid / 2;
  cv::Mat oy(grid, cells, CV_64F, cv::Scalar(0));
  for (int k = 0; k < grid; ++k) {
    const double lo = k - centre - 0.5, hi = lo + 1;
    for (int n = 0; n < cells; ++n) {
      const double c_lo = -g.aperture_mm / g.dx_p / 2 + n * cell_samples, c_hi = c_lo + cell_samples;
      oy.at<double>(k, n) = std::max(0.0, std::min(hi, c_hi) - std::max(lo, c_lo));
    }
  }
  return oy * transmittance * oy.t();
}

// The pupil's complex field: amplitude sqrt(intensity), the defocus phase of blur_px and the linear
// phase that shifts the content by the offset (CV_64FC2).
cv::Mat pupil_field(const cv::Mat& intensity, const FresnelGrid& g, double blur_px, cv::Point2d offset_px) {
  const int grid = g.grid, q = g.q;
  const int centre = grid / 2;
  const double lambda_mm = g.lambda_mm, s_mm = g.s_mm, aperture_mm = g.aperture_mm, dx_p = g.dx_p;
  // Content shift (in sensor samples) so q×q sub-cells are centred on samples, plus the offset.
  const double shift_x = q / 2.0 - 0.5 - q / 2 + offset_px.x * q;
  const double shift_y = q / 2.0 - 0.5 - q / 2 + offset_px.y * q;
  const double blur_mm = blur_px * g.pitch_mm;
  cv::Mat field(grid, grid, CV_64FC2);
  for (int ky = 0; ky < grid; ++ky) {
    const double y_mm = (ky - centre) * dx_p;
    for (int kx = 0; kx < grid; ++kx) {
      const double t = intensity.at<double>(ky, kx);
      if (t <= 0) {
        field.at<cv::Vec2d>(ky, kx) = {0, 0};
        continue;
      }
      const double x_mm = (kx - centre) * dx_p;
      // eq 2.1, Q_d: defocus phase −π·b·r²/(λ·s·A); stationary phase maps pupil r to sensor −(b/A)·r,
      // so b > 0 rotates the pattern by 180° as the geometric model does. The linear term shifts.
      const double phase = -M_PI * blur_mm * (x_mm * x_mm + y_mm * y_mm) / (lambda_mm * s_mm * aperture_mm) +
                           2 * M_PI * (kx * shift_x + ky * shift_y) / grid;
      const double amplitude = std::sqrt(t);
      field.at<cv::Vec2d>(ky, kx) = {amplitude * std::cos(phase), amplitude * std::sin(phase)};
    }
  }
  return field;
}

// The sensor intensity |spectrum|² summed over each pixel's q×q samples: side × side, CV_64F.
cv::Mat pixel_intensity(const cv::Mat& spectrum, const FresnelGrid& g) {
  const int grid = g.grid, q = g.q, side = g.side;
  // Sample m reads the intensity at x = (m − centre_m)·dx_s with the zero frequency at m = 0.
  cv::Mat psf(side, side, CV_64F, cv::Scalar(0));
  const int kc = side / 2;
  for (int i = 0; i < side; ++i) {
    for (int j = 0; j < side; ++j) {
      double sum = 0;
      for (int a = 0; a < q; ++a) {
        const int my = ((i - kc) * q + a - q / 2 + 2 * grid) % grid;
        for (int b = 0; b < q; ++b) {
          const int mx = ((j - kc) * q + b - q / 2 + 2 * grid) % grid;
          const cv::Vec2d v = spectrum.at<cv::Vec2d>(my, mx);
          sum += v[0] * v[0] + v[1] * v[1];
        }
      }
      psf.at<double>(i, j) = sum;
    }
  }
  return psf;
}

}  // namespace

cv::Mat diffraction_psf(const cv::Mat& pattern, double blur_px, const DiffractionOptics& optics,
                        cv::Point2d offset_px, int size) {
  if (!std::isfinite(blur_px)) throw std::invalid_argument("blur_px must be finite");
  require_finite_offset(offset_px);
  require_valid_optics(optics);
  const cv::Mat transmittance = validated_pattern(pattern);
  const FresnelGrid g = fresnel_grid(optics, blur_px, offset_px, size);
  const cv::Mat field = pupil_field(pupil_intensity(transmittance, g), g, blur_px, offset_px);
  cv::Mat spectrum;
  cv::dft(field, spectrum);
  cv::Mat psf = pixel_intensity(spectrum, g);
  return normalised_to_unit_energy(psf, "diffraction_psf");
}

cv::Mat psf_to_otf(const cv::Mat& psf, cv::Size size) {
  if (psf.empty() || psf.channels() != 1 || (psf.depth() != CV_32F && psf.depth() != CV_64F)) {
    throw std::invalid_argument("psf must be a non-empty single-channel CV_32F or CV_64F matrix");
  }
  if (psf.rows > size.height || psf.cols > size.width) {
    throw std::invalid_argument("psf (" + std::to_string(psf.cols) + "x" + std::to_string(psf.rows) +
                                ") is larger than the OTF size (" + std::to_string(size.width) + "x" +
                                std::to_string(size.height) + ")");
  }
  cv::Mat kernel;
  psf.convertTo(kernel, CV_32F);
  cv::Mat padded(size, CV_32F, cv::Scalar(0));
  const int cy = psf.rows / 2, cx = psf.cols / 2;
  for (int i = 0; i < kernel.rows; ++i) {
    const int y = (i - cy + size.height) % size.height;
    const float* src = kernel.ptr<float>(i);
    float* dst = padded.ptr<float>(y);
    for (int j = 0; j < kernel.cols; ++j) dst[(j - cx + size.width) % size.width] = src[j];
  }
  cv::Mat otf;
  cv::dft(padded, otf, cv::DFT_COMPLEX_OUTPUT);
  return otf;
}

}  // namespace psfcam::optics
