#pragma once
// Scene textures: procedural ones with natural-image (1/f) statistics, and image files.
// Radiance is relative: 1 = a white surface; values above 1 are allowed (highlights).

#include <cstdint>
#include <filesystem>
#include <opencv2/core.hpp>

namespace psfcam::sim {

struct PinkTextureParams {
  double spectrum_exponent = 2.0;  // power spectrum ∝ |ξ|^-exponent (natural images: ≈ 2)
  double mean = 0.5;
  double contrast_std = 0.15;  // std of the radiance
  double anisotropy = 1.0;     // > 1 stretches the grain along x (wood)
  double min_value = 0.02, max_value = 0.98;
};

// A CV_32F texture whose power spectrum falls as |ξ|^-exponent, with the given mean and std, clipped.
cv::Mat pink_noise_texture(cv::Size size, std::uint64_t seed, const PinkTextureParams& params = {});

// The thesis's two staircase textures (§4.4.1): "strong" (broad-band, high contrast) and "weak"
// (low-contrast, low-frequency, grain-stretched "wood").
cv::Mat strong_texture(cv::Size size, std::uint64_t seed);
cv::Mat weak_wood_texture(cv::Size size, std::uint64_t seed);

// An image file as a grey radiance texture in [0,1] (RGB → luminance, Rec. 601 weights since the
// sensor is mono), tiled with mirroring to cover `size` and shifted so its centre is the canvas centre.
cv::Mat texture_from_file(const std::filesystem::path& path, cv::Size size);

}  // namespace psfcam::sim
