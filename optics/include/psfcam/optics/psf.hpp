#pragma once

// Point spread functions on a pixel grid and their optical transfer functions. Pure math, no I/O.
//
// Conventions (see optics/README.md):
// - Every PSF is CV_32F, energy (sum) 1, square with an odd side; the optical axis point (offset 0)
//   is the centre of pixel (side/2, side/2). offset_px moves the shape's centre by (x, y) pixels
//   (x to the right / columns, y down / rows).
// - Sampling is area-correct: each pixel holds the integral of the continuous shape over the pixel's
//   square (exact for the pillbox, the Gaussian and piecewise-constant aperture patterns).
// - Blur sizes are signed diameters in pixels of the aperture pattern's full frame (docs/methods.md §1):
//   negative (in front of the focal plane) shows the pattern as stored, row 0 at the top; positive
//   (behind the focal plane) shows it rotated 180°.
// - size 0 picks the smallest odd side that holds the whole shape; a given size must be odd and
//   positive — a shape larger than it is cut off and the rest renormalised to energy 1.

#include <opencv2/core.hpp>

namespace psfcam::optics {

// Uniform disc ("pillbox") of the given diameter — the defocus PSF of a circular aperture.
// diameter 0 is a point (all energy in the pixel holding the centre).
cv::Mat pillbox_psf(double diameter_px, cv::Point2d offset_px = {}, int size = 0);

// Isotropic Gaussian of standard deviation std_px, integrated exactly over each pixel (erf). The
// automatic size holds ±4σ.
cv::Mat gaussian_psf(double std_px, cv::Point2d offset_px = {}, int size = 0);

// Aperture pattern (N×N CV_32F transmittance in [0,1], binary or grey) scaled so its full frame spans
// |blur_px| pixels, rotated 180° when blur_px > 0. Each pattern cell is a uniform square, integrated
// exactly over the pixels it overlaps.
cv::Mat aperture_psf(const cv::Mat& pattern, double blur_px, cv::Point2d offset_px = {}, int size = 0);

// Fresnel (wave-optics) defocus PSF, eq 2.1: PSF = |F(W·Q_d)|², W the pupil amplitude (sqrt of the
// pattern's intensity transmittance) over a square frame of side A = f/N, Q_d the quadratic
// defocus phase exp(−iπ·r²·b/(λ·s·A)) for a signed geometric blur b (mm) with the sensor at s from the
// lens. Sampled `supersample`× finer than the pixels and box-integrated to pixels.
struct DiffractionOptics {
  double wavelength_nm = 550.0;  // monochromatic; green by default
  double focal_length_mm = 9.0;  // with f_number gives the aperture diameter A = f/N
  double f_number = 1.4;
  double lens_sensor_mm = 9.0;  // s, the Fraunhofer distance; ≈ f for distant scenes
  double pixel_pitch_um = 2.2;
  int supersample = 4;  // sensor-plane samples per pixel
};
cv::Mat diffraction_psf(const cv::Mat& pattern, double blur_px, const DiffractionOptics& optics,
                        cv::Point2d offset_px = {}, int size = 0);

// Diameter of the first dark ring of the in-focus Airy pattern, 2.44·λ·N, in pixels.
double airy_diameter_px(const DiffractionOptics& optics);

// Optical transfer function of a PSF for images of `size`: the PSF zero-padded to `size` with its
// centre pixel (rows/2, cols/2) moved to (0,0) (circular shift), then cv::dft with complex output.
// Returns CV_32FC2 in cv::dft's layout, so multiplying an image's DFT by it convolves without shift.
// Throws std::invalid_argument when the PSF is larger than size or not single-channel float.
cv::Mat psf_to_otf(const cv::Mat& psf, cv::Size size);

}  // namespace psfcam::optics
