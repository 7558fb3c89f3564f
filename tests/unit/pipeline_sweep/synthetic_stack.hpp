#pragma once
// Synthetic focal stacks for the sweep tests: a 1/f texture, a known in-focus index per pixel and
// a Gaussian blur whose width grows with |frame − true index|. Layered per index region (no
// occlusion modelling — the simulator does that); deterministic for a given seed.

#include <cmath>
#include <map>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "synthetic_images.hpp"

namespace psfcam::pipeline::sweep::testing {

using psfcam::testing::one_over_f_texture;

struct SyntheticStack {
  cv::Mat sharp;                // CV_32F ground-truth texture
  cv::Mat true_index;           // CV_32F in-focus frame index
  std::vector<cv::Mat> frames;  // CV_32F 0..1
};

// Blur σ (px) of a frame `distance` frames away from focus.
inline double blur_sigma_px(double distance, double px_per_frame) {
  return px_per_frame * std::abs(distance);
}

inline cv::Mat blur_by(const cv::Mat& img, double sigma) {
  if (sigma < 0.05) return img.clone();
  cv::Mat out;
  cv::GaussianBlur(img, out, cv::Size(), sigma, 0, cv::BORDER_REFLECT);
  return out;
}

// `true_index` takes a few distinct values (regions); each frame composites the texture blurred
// for each region by the region masks.
inline SyntheticStack render_stack(const cv::Mat& sharp, const cv::Mat& true_index, int frame_count,
                                   double px_per_frame, double noise_sigma, std::uint64_t seed) {
  SyntheticStack s;
  s.sharp = sharp;
  s.true_index = true_index;
  std::map<float, cv::Mat> regions;
  for (int y = 0; y < true_index.rows; ++y)
    for (int x = 0; x < true_index.cols; ++x) {
      const float v = true_index.at<float>(y, x);
      if (!regions.count(v)) regions[v] = cv::Mat(true_index.size(), CV_8U, cv::Scalar(0));
      regions[v].at<unsigned char>(y, x) = 255;
    }
  cv::RNG rng(seed);
  for (int i = 0; i < frame_count; ++i) {
    cv::Mat frame(sharp.size(), CV_32F, cv::Scalar(0));
    for (const auto& [t, mask] : regions)
      blur_by(sharp, blur_sigma_px(i - t, px_per_frame)).copyTo(frame, mask);
    cv::Mat noise(sharp.size(), CV_32F);
    rng.fill(noise, cv::RNG::NORMAL, 0.0, noise_sigma);
    frame += noise;
    s.frames.push_back(frame);
  }
  return s;
}

// A staircase of `steps` vertical bands from index `first` to `last`.
inline cv::Mat staircase_index(cv::Size size, int steps, float first, float last) {
  cv::Mat idx(size, CV_32F);
  for (int x = 0; x < size.width; ++x) {
    const int band = std::min(steps - 1, x * steps / size.width);
    const float v = steps > 1 ? first + (last - first) * static_cast<float>(band) / (steps - 1) : first;
    idx.col(x).setTo(v);
  }
  return idx;
}

// Fraction of pixels (in `mask` if given) whose |estimate − truth| ≤ tol; NaN estimates count as wrong.
inline double fraction_within(const cv::Mat& estimate, const cv::Mat& truth, double tol,
                              const cv::Mat& mask = {}, int border_px = 0) {
  int ok = 0, total = 0;
  for (int y = border_px; y < truth.rows - border_px; ++y)
    for (int x = border_px; x < truth.cols - border_px; ++x) {
      if (!mask.empty() && !mask.at<unsigned char>(y, x)) continue;
      ++total;
      const float e = estimate.at<float>(y, x);
      if (!std::isnan(e) && std::abs(e - truth.at<float>(y, x)) <= tol) ++ok;
    }
  return total > 0 ? static_cast<double>(ok) / total : 0.0;
}

inline double psnr_db(const cv::Mat& a, const cv::Mat& b, int border_px = 0) {
  const cv::Rect roi(border_px, border_px, a.cols - 2 * border_px, a.rows - 2 * border_px);
  cv::Mat d = a(roi) - b(roi);
  const double mse = cv::mean(d.mul(d))[0];
  return 10.0 * std::log10(1.0 / std::max(mse, 1e-20));
}

}  // namespace psfcam::pipeline::sweep::testing
