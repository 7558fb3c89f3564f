#pragma once
// The simulator's own forward PSFs. They are deliberately stricter than the pipeline's models
// (no inverse crime): the aperture pattern is rasterised with sub-pixel supersampling (every sensor
// pixel integrates the scaled pattern over its area), a focus change during the exposure is
// integrated in time, and a diffuser's kernel is convolved with the lens PSF (prop. 5.2.2).
// Kernels are CV_32FC1, odd-sized, centred, and sum to 1.

#include <opencv2/core.hpp>

#include "psfcam/sim/rig_model.hpp"

namespace psfcam::sim {

// LCoS transmittance of a pattern p in [0,1]: fill·(p + (1-p)/contrast) (thesis §3.4.2).
cv::Mat lcos_transmittance(const cv::Mat& pattern, double fill_factor, double contrast);

// Light the aperture passes relative to the lens's open circular aperture of the same diameter
// (the pattern's full frame spans the aperture diameter; the open aperture is its inscribed disk).
// Empty transmittance = open aperture = 1.
double aperture_throughput(const cv::Mat& transmittance);

// Half-size (pixels) of a kernel holding a pattern scaled to |blur_px|.
int aperture_psf_radius_px(double blur_px);

// The aperture transmittance (empty = open disk) scaled so its full frame spans |blur_px| pixels on
// the sensor, rotated 180° for positive (behind the focal plane) blur, area-integrated over each
// pixel by supersampling, accumulated with `weight` into `kernel` (odd square CV_32F; the pattern
// is centred on the kernel's centre pixel). Not normalised.
void accumulate_aperture_psf(const cv::Mat& transmittance, double blur_px, double weight, cv::Mat& kernel);

// Normalised defocus PSF for a blur that changes linearly from blur_start_px to blur_end_px during
// the exposure (a focal sweep): the time average of the instantaneous PSFs.
cv::Mat defocus_psf(const cv::Mat& transmittance, double blur_start_px, double blur_end_px);

// Diffusion kernel of size parameter r_px (eq 5.3): Gaussian with std r, or pillbox of radius r
// (area-sampled). Normalised.
cv::Mat diffusion_kernel(DiffuserProfile profile, double r_px);

// PSF radius on the sensor in pixels for a scene point Z mm behind a diffuser that is U mm from the
// lens, sensor at V mm, field angle alpha (eq 5.3: r = m·Z·tanθ / cos²α, m = V/(Z+U)).
double diffusion_radius_px(const RigOptics& optics, double lens_sensor_mm, double z_behind_diffuser_mm,
                           double cos2_alpha);

// The rig's lens aberration kernel L (RigOptics::aberration_*): odd square CV_32F, sum 1; a 1×1
// unit kernel for an ideal lens. The flare is area-sampled (bilinear splats of 16 samples per pixel
// of length); the core is a pixel-integrated Gaussian.
cv::Mat lens_aberration_kernel(const RigOptics& optics);

// Full linear convolution of two small kernels (result size a+b-1), renormalised to sum 1.
cv::Mat convolve_kernels(const cv::Mat& a, const cv::Mat& b);

// Linear (zero-padded) convolution of `src` (CV_32FC1 or CV_32FC2) with `kernel`, added into `acc`
// (same type as src) with src's top-left pixel at `origin` in acc; parts falling outside acc are dropped.
void convolve_add(const cv::Mat& src, const cv::Mat& kernel, cv::Point origin, cv::Mat& acc);

}  // namespace psfcam::sim
