#pragma once
// Synthetic diffusion pairs for tests that need exact control (a single diffusion size, a chosen
// reflection, an asymmetric lens PSF): a random texture, the clear image = texture ⊗ lens PSF, the
// diffused image = clear ⊗ diffusion kernel. The kernels come from optics/psf.hpp (the shared PSF
// shapes), not from the estimator's own spectra, and are applied in the image domain.

#include <cstdint>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "psfcam/optics/psf.hpp"
#include "synthetic_images.hpp"

namespace psfcam::test {

// Band-limited random texture in ~0.2..0.8: white noise smoothed at several scales and summed
// (a rough 1/f spectrum), so it has detail at every scale the diffusion kernels probe.
inline cv::Mat random_texture(cv::Size size, std::uint64_t seed) {
  cv::RNG rng(seed);
  cv::Mat acc(size, CV_32FC1, cv::Scalar(0));
  for (double sigma : {0.8, 1.6, 3.2, 6.4}) {
    cv::Mat n(size, CV_32FC1);
    rng.fill(n, cv::RNG::NORMAL, 0.0, 1.0);
    cv::GaussianBlur(n, n, cv::Size(0, 0), sigma, sigma, cv::BORDER_REFLECT);
    cv::Scalar mean, sd;
    cv::meanStdDev(n, mean, sd);
    acc += n / sd[0];
  }
  cv::Scalar mean, sd;
  cv::meanStdDev(acc, mean, sd);
  cv::Mat out;
  acc.convertTo(out, CV_32F, 0.12 / sd[0], 0.5 - 0.12 * mean[0] / sd[0]);
  return out;
}

// image ⊗ kernel, the tests' one true convolution.
using psfcam::testing::convolve;

inline void add_noise(cv::Mat& image, double sigma, std::uint64_t seed) {
  if (sigma <= 0.0) return;
  cv::RNG rng(seed);
  cv::Mat n(image.size(), CV_32FC1);
  rng.fill(n, cv::RNG::NORMAL, 0.0, sigma);
  image += n;
}

// Gaussian diffusion kernel of std r (pillbox: radius r) from the shared PSF shapes.
inline cv::Mat shared_diffusion_kernel(bool pillbox, double r) {
  return pillbox ? optics::pillbox_psf(2.0 * r) : optics::gaussian_psf(r);
}

}  // namespace psfcam::test
