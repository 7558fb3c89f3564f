#include "psfcam/sim/texture.hpp"

#include <cmath>
#include <opencv2/imgproc.hpp>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/sim/rig_model.hpp"

namespace psfcam::sim {

cv::Mat pink_noise_texture(cv::Size size, std::uint64_t seed, const PinkTextureParams& p) {
  const int h = cv::getOptimalDFTSize(size.height), w = cv::getOptimalDFTSize(size.width);
  cv::Mat white(h, w, CV_32F);
  cv::RNG rng(seed ^ 0x9e3779b97f4a7c15ULL);
  rng.fill(white, cv::RNG::NORMAL, 0.0, 1.0);
  cv::Mat spec;
  cv::dft(white, spec, cv::DFT_COMPLEX_OUTPUT);
  // Amplitude ∝ |ξ|^(-exponent/2); the lowest frequency is floored at one cycle per image.
  const double half = -p.spectrum_exponent / 2.0;
  for (int y = 0; y < h; ++y) {
    const double fy = (y <= h / 2 ? y : y - h) / static_cast<double>(h);
    auto* row = spec.ptr<cv::Vec2f>(y);
    for (int x = 0; x < w; ++x) {
      const double fx = (x <= w / 2 ? x : x - w) / static_cast<double>(w) * p.anisotropy;
      const double f = std::max(std::hypot(fx, fy), 1.0 / std::max(w, h));
      const float a = (x == 0 && y == 0) ? 0.0f : static_cast<float>(std::pow(f, half));
      row[x] *= a;
    }
  }
  cv::Mat tex;
  cv::dft(spec, tex, cv::DFT_INVERSE | cv::DFT_REAL_OUTPUT | cv::DFT_SCALE);
  tex = tex(cv::Rect(0, 0, size.width, size.height)).clone();
  cv::Scalar mean, std;
  cv::meanStdDev(tex, mean, std);
  tex.convertTo(tex, CV_32F, p.contrast_std / std::max(1e-12, std[0]),
                p.mean - mean[0] * p.contrast_std / std::max(1e-12, std[0]));
  cv::min(cv::max(tex, p.min_value), p.max_value, tex);
  return tex;
}

cv::Mat strong_texture(cv::Size size, std::uint64_t seed) {
  PinkTextureParams p;
  p.spectrum_exponent = 1.6;  // flatter than 1/f² keeps contrast at high frequencies
  p.contrast_std = 0.2;
  return pink_noise_texture(size, seed, p);
}

cv::Mat weak_wood_texture(cv::Size size, std::uint64_t seed) {
  PinkTextureParams p;
  p.spectrum_exponent = 2.6;
  p.contrast_std = 0.04;
  p.mean = 0.45;
  p.anisotropy = 8.0;
  cv::Mat grain = pink_noise_texture(size, seed, p);
  // Growth rings: a slowly varying sinusoid across the grain, warped by the grain itself.
  cv::Mat out(size, CV_32F);
  for (int y = 0; y < size.height; ++y) {
    const float* g = grain.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < size.width; ++x)
      o[x] =
          g[x] + 0.02f * static_cast<float>(std::sin(2.0 * 3.14159265 * (y / 37.0 + 12.0 * (g[x] - 0.45))));
  }
  return out;
}

cv::Mat texture_from_file(const std::filesystem::path& path, cv::Size size) {
  cv::Mat img;
  try {
    img = imageio::read_image(path);
  } catch (const std::exception& e) {
    throw SimError("texture", std::string("cannot read texture file: ") + e.what());
  }
  if (img.empty()) throw SimError("texture", "cannot read texture file " + path.string());
  cv::Mat grey;
  if (img.channels() == 3)
    cv::cvtColor(img, grey, cv::COLOR_BGR2GRAY);
  else if (img.channels() == 4)
    cv::cvtColor(img, grey, cv::COLOR_BGRA2GRAY);
  else
    grey = img;
  double scale = 1.0;
  if (grey.depth() == CV_8U)
    scale = 1.0 / 255.0;
  else if (grey.depth() == CV_16U)
    scale = 1.0 / 65535.0;
  cv::Mat f;
  grey.convertTo(f, CV_32F, scale);
  const int top = std::max(0, (size.height - f.rows + 1) / 2),
            left = std::max(0, (size.width - f.cols + 1) / 2);
  cv::Mat tiled = f;
  while (tiled.rows < size.height || tiled.cols < size.width) {
    cv::Mat bigger;
    cv::copyMakeBorder(tiled, bigger, std::min(tiled.rows, top + 1), std::min(tiled.rows, top + 1),
                       std::min(tiled.cols, left + 1), std::min(tiled.cols, left + 1), cv::BORDER_REFLECT);
    tiled = bigger;
  }
  const int y0 = (tiled.rows - size.height) / 2, x0 = (tiled.cols - size.width) / 2;
  return tiled(cv::Rect(x0, y0, size.width, size.height)).clone();
}

}  // namespace psfcam::sim
