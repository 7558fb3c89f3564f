#include "psfcam/sim/psf.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <opencv2/imgproc.hpp>

namespace psfcam::sim {

cv::Mat lcos_transmittance(const cv::Mat& pattern, double fill_factor, double contrast) {
  if (pattern.empty()) return {};
  if (pattern.channels() != 1 || pattern.rows != pattern.cols)
    throw SimError("aperture", "expected a square single-channel pattern");
  cv::Mat p;
  pattern.convertTo(p, CV_32F);
  cv::min(cv::max(p, 0.0), 1.0, p);
  const double leak = std::isfinite(contrast) ? 1.0 / contrast : 0.0;
  // fill·(p + (1-p)/contrast) = fill·(leak + p·(1-leak))
  cv::Mat t;
  p.convertTo(t, CV_32F, fill_factor * (1.0 - leak), fill_factor * leak);
  return t;
}

double aperture_throughput(const cv::Mat& transmittance) {
  if (transmittance.empty()) return 1.0;
  return cv::mean(transmittance)[0] * 4.0 / std::numbers::pi;
}

int aperture_psf_radius_px(double blur_px) {
  return static_cast<int>(std::ceil(std::abs(blur_px) / 2.0)) + 1;
}

void accumulate_aperture_psf(const cv::Mat& transmittance, double blur_px, double weight, cv::Mat& kernel) {
  CV_Assert(kernel.type() == CV_32FC1 && kernel.rows == kernel.cols && kernel.rows % 2 == 1);
  const int c = kernel.rows / 2;
  const double size = std::abs(blur_px);
  // Below ~1/16 px the pattern lies inside one pixel: the pixel integral is a delta.
  if (size < 1.0 / 16.0) {
    kernel.at<float>(c, c) += static_cast<float>(weight);
    return;
  }
  // At least ~32 samples across the pattern, at least 4 per pixel.
  const int ss = std::clamp(static_cast<int>(std::ceil(32.0 / size)), 4, 64);
  const int n = transmittance.empty() ? 0 : transmittance.rows;
  const double flip = blur_px > 0 ? -1.0 : 1.0;  // behind the focal plane: rotated 180°
  const int reach = std::min(c, static_cast<int>(std::ceil(size / 2.0)) + 1);
  double total = 0.0;
  cv::Mat local(2 * reach + 1, 2 * reach + 1, CV_64F, cv::Scalar(0));
  for (int ky = -reach; ky <= reach; ++ky) {
    for (int kx = -reach; kx <= reach; ++kx) {
      double sum = 0.0;
      for (int sy = 0; sy < ss; ++sy) {
        const double y = ky - 0.5 + (sy + 0.5) / ss;
        const double a_y = flip * y / size;  // pattern coordinate in [-0.5, 0.5]
        if (a_y < -0.5 || a_y >= 0.5) continue;
        for (int sx = 0; sx < ss; ++sx) {
          const double x = kx - 0.5 + (sx + 0.5) / ss;
          const double a_x = flip * x / size;
          if (a_x < -0.5 || a_x >= 0.5) continue;
          if (n == 0) {
            if (a_x * a_x + a_y * a_y <= 0.25) sum += 1.0;
          } else {
            const int col = std::min(n - 1, static_cast<int>((a_x + 0.5) * n));
            const int row = std::min(n - 1, static_cast<int>((a_y + 0.5) * n));
            sum += transmittance.at<float>(row, col);
          }
        }
      }
      local.at<double>(ky + reach, kx + reach) = sum;
      total += sum;
    }
  }
  if (total <= 0.0) {
    kernel.at<float>(c, c) += static_cast<float>(weight);
    return;
  }
  for (int ky = -reach; ky <= reach; ++ky)
    for (int kx = -reach; kx <= reach; ++kx)
      kernel.at<float>(c + ky, c + kx) +=
          static_cast<float>(weight * local.at<double>(ky + reach, kx + reach) / total);
}

cv::Mat defocus_psf(const cv::Mat& transmittance, double blur_start_px, double blur_end_px) {
  const int radius = aperture_psf_radius_px(std::max(std::abs(blur_start_px), std::abs(blur_end_px)));
  cv::Mat kernel(2 * radius + 1, 2 * radius + 1, CV_32F, cv::Scalar(0));
  // Time steps no coarser than 0.25 px of blur change (the focus moves at constant speed).
  const int steps = std::max(1, static_cast<int>(std::ceil(std::abs(blur_end_px - blur_start_px) / 0.25)));
  for (int i = 0; i < steps; ++i) {
    const double t = (i + 0.5) / steps;
    accumulate_aperture_psf(transmittance, blur_start_px + t * (blur_end_px - blur_start_px), 1.0 / steps,
                            kernel);
  }
  kernel /= cv::sum(kernel)[0];
  return kernel;
}

cv::Mat diffusion_kernel(DiffuserProfile profile, double r_px) {
  r_px = std::max(0.0, r_px);
  if (profile == DiffuserProfile::gaussian) {
    if (r_px < 0.05) return cv::Mat(1, 1, CV_32F, cv::Scalar(1.0f));
    const int radius = static_cast<int>(std::ceil(4.0 * r_px));
    // Pixel-integrated Gaussian: erf differences over each pixel's extent.
    std::vector<double> w(static_cast<std::size_t>(2 * radius + 1));
    const double s = r_px * std::numbers::sqrt2;
    for (int i = -radius; i <= radius; ++i)
      w[static_cast<std::size_t>(i + radius)] = 0.5 * (std::erf((i + 0.5) / s) - std::erf((i - 0.5) / s));
    cv::Mat k(2 * radius + 1, 2 * radius + 1, CV_32F);
    for (int y = 0; y < k.rows; ++y)
      for (int x = 0; x < k.cols; ++x)
        k.at<float>(y, x) =
            static_cast<float>(w[static_cast<std::size_t>(y)] * w[static_cast<std::size_t>(x)]);
    k /= cv::sum(k)[0];
    return k;
  }
  // Pillbox of radius r = open disk of diameter 2r.
  const int radius = aperture_psf_radius_px(2.0 * r_px);
  cv::Mat k(2 * radius + 1, 2 * radius + 1, CV_32F, cv::Scalar(0));
  accumulate_aperture_psf(cv::Mat(), 2.0 * r_px, 1.0, k);
  return k;
}

cv::Mat lens_aberration_kernel(const RigOptics& o) {
  const double len = o.aberration_coma_px;
  cv::Mat flare;
  if (len > 0.0) {
    const int radius = static_cast<int>(std::ceil(len)) + 1;
    flare = cv::Mat(2 * radius + 1, 2 * radius + 1, CV_32F, cv::Scalar(0));
    const double a = o.aberration_coma_angle_deg * std::numbers::pi / 180.0;
    const double dx = std::cos(a), dy = -std::sin(a);  // image rows grow downwards
    const int samples = std::max(16, static_cast<int>(std::ceil(16.0 * len)));
    for (int i = 0; i < samples; ++i) {
      const double t = (i + 0.5) / samples;  // 0 at the core, 1 at the tail
      const double w = 1.0 - t;              // the flare fades linearly to its tip
      const double x = radius + t * len * dx, y = radius + t * len * dy;
      const int x0 = static_cast<int>(std::floor(x)), y0 = static_cast<int>(std::floor(y));
      const double fx = x - x0, fy = y - y0;
      flare.at<float>(y0, x0) += static_cast<float>(w * (1 - fx) * (1 - fy));
      flare.at<float>(y0, x0 + 1) += static_cast<float>(w * fx * (1 - fy));
      flare.at<float>(y0 + 1, x0) += static_cast<float>(w * (1 - fx) * fy);
      flare.at<float>(y0 + 1, x0 + 1) += static_cast<float>(w * fx * fy);
    }
    flare /= cv::sum(flare)[0];
  }
  const cv::Mat core = diffusion_kernel(DiffuserProfile::gaussian, o.aberration_blur_px);
  if (flare.empty()) return core;
  return convolve_kernels(flare, core);
}

double diffusion_radius_px(const RigOptics& o, double lens_sensor_mm, double z_mm, double cos2_alpha) {
  if (z_mm <= 0.0) return 0.0;
  const double m = lens_sensor_mm / (z_mm + o.diffuser_distance_mm);
  const double tan_theta = std::tan(o.diffuser_angle_deg * std::numbers::pi / 180.0);
  return m * z_mm * tan_theta / cos2_alpha / o.pixel_pitch_mm();  // eq 5.3
}

cv::Mat convolve_kernels(const cv::Mat& a, const cv::Mat& b) {
  if (a.total() == 1) return b.clone();
  if (b.total() == 1) return a.clone();
  cv::Mat out(a.rows + b.rows - 1, a.cols + b.cols - 1, CV_32F, cv::Scalar(0));
  convolve_add(a, b, cv::Point(b.cols / 2, b.rows / 2), out);
  out /= cv::sum(out)[0];
  return out;
}

void convolve_add(const cv::Mat& src, const cv::Mat& kernel, cv::Point origin, cv::Mat& acc) {
  CV_Assert(src.type() == acc.type() && kernel.type() == CV_32FC1 && kernel.rows % 2 == 1 &&
            kernel.cols % 2 == 1);
  const int ry = kernel.rows / 2, rx = kernel.cols / 2;
  // Output region of the full linear convolution, in acc coordinates, clipped to acc.
  const cv::Rect full(origin.x - rx, origin.y - ry, src.cols + 2 * rx, src.rows + 2 * ry);
  const cv::Rect clipped = full & cv::Rect(0, 0, acc.cols, acc.rows);
  if (clipped.empty()) return;
  if (kernel.total() == 1) {
    const cv::Rect s = cv::Rect(origin, src.size()) & cv::Rect(0, 0, acc.cols, acc.rows);
    if (s.empty()) return;
    cv::Mat dst = acc(s);
    cv::scaleAdd(src(cv::Rect(s.x - origin.x, s.y - origin.y, s.width, s.height)), kernel.at<float>(0, 0),
                 dst, dst);
    return;
  }
  cv::Mat padded;
  cv::copyMakeBorder(src, padded, ry, ry, rx, rx, cv::BORDER_CONSTANT, cv::Scalar::all(0));
  cv::Mat out;
  if (kernel.rows <= 11) {
    // Small kernels: direct filtering (filter2D correlates, so flip the kernel).
    cv::Mat flipped;
    cv::flip(kernel, flipped, -1);
    cv::filter2D(padded, out, -1, flipped, cv::Point(-1, -1), 0.0, cv::BORDER_CONSTANT);
  } else {
    // Large kernels: one FFT product per channel pair; colour and alpha travel as the real and
    // imaginary parts of one complex image (the kernel is real, so they do not mix).
    const int h = cv::getOptimalDFTSize(padded.rows + ry), w = cv::getOptimalDFTSize(padded.cols + rx);
    cv::Mat big(h, w, CV_32FC2, cv::Scalar::all(0));
    if (src.channels() == 2) {
      padded.copyTo(big(cv::Rect(0, 0, padded.cols, padded.rows)));
    } else {
      cv::Mat planes[] = {padded, cv::Mat::zeros(padded.size(), CV_32F)};
      cv::merge(planes, 2, big(cv::Rect(0, 0, padded.cols, padded.rows)));
    }
    // Kernel centred at the origin (circularly), so the product is aligned with `padded`.
    cv::Mat kbig(h, w, CV_32F, cv::Scalar(0));
    for (int y = 0; y < kernel.rows; ++y)
      for (int x = 0; x < kernel.cols; ++x)
        kbig.at<float>((y - ry + h) % h, (x - rx + w) % w) = kernel.at<float>(y, x);
    cv::Mat kspec, spec;
    cv::dft(kbig, kspec, cv::DFT_COMPLEX_OUTPUT);
    cv::dft(big, spec, cv::DFT_COMPLEX_INPUT | cv::DFT_COMPLEX_OUTPUT);
    cv::mulSpectrums(spec, kspec, spec, 0);
    cv::Mat res;
    cv::dft(spec, res, cv::DFT_INVERSE | cv::DFT_SCALE | cv::DFT_COMPLEX_OUTPUT);
    res = res(cv::Rect(0, 0, padded.cols, padded.rows));
    if (src.channels() == 1) {
      cv::extractChannel(res, out, 0);
    } else {
      out = res;
    }
  }
  // `out` covers `full`; add the clipped part.
  cv::Mat dst = acc(clipped);
  dst += out(cv::Rect(clipped.x - full.x, clipped.y - full.y, clipped.width, clipped.height));
}

}  // namespace psfcam::sim
