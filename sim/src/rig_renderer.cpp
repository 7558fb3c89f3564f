// Placeholder renderer: a fixed 1/f-like texture with Gaussian defocus from the thin-lens model,
// plus Gaussian read noise. The physically based renderer replaces this.
#include "psfcam/sim/rig_renderer.hpp"

#include <opencv2/imgproc.hpp>

#include <cmath>
#include <random>

namespace psfcam::sim {
namespace {

class SimpleRenderer final : public RigRenderer {
 public:
  explicit SimpleRenderer(const nlohmann::json& rig) {
    const auto& optics = rig.value("optics", nlohmann::json::object());
    focal_mm_ = optics.value("focal_length_mm", 9.0);
    f_number_ = optics.value("f_number", 1.4);
    pitch_mm_ = optics.value("pixel_pitch_um", 2.2) * 1e-3;
    sensor_offset_mm_ = optics.value("sensor_distance_at_zero_mm", focal_mm_);
    depth_m_ = rig.value("scene", nlohmann::json::object()).value("depth_m", 1.0);
  }

  cv::Mat render(const OpticalState& s) override {
    if (texture_.cols != s.width || texture_.rows != s.height) make_texture(s.width, s.height);
    const double u = sensor_offset_mm_ + 0.5 * (s.focus_start_mm + s.focus_end_mm);
    const double z = depth_m_ * 1000.0;
    const double v = 1.0 / (1.0 / focal_mm_ - 1.0 / z);
    const double blur_px = (focal_mm_ / f_number_) * std::abs(u - v) / v / pitch_mm_;
    cv::Mat img;
    const double sigma = std::max(0.3, blur_px / 4.0);
    cv::GaussianBlur(texture_, img, cv::Size(), sigma);
    cv::Mat noise(img.size(), CV_32F);
    cv::randn(noise, 0.0, 0.002);
    img += noise;
    const double full = std::ldexp(1.0, s.bit_depth) - 1.0;
    cv::Mat out;
    img.convertTo(out, CV_16U, full);
    return out;
  }

 private:
  void make_texture(int w, int h) {
    cv::Mat acc(h, w, CV_32F, cv::Scalar(0.5));
    cv::RNG rng(7);
    for (int octave = 0; octave < 6; ++octave) {
      const int cw = std::max(2, w >> (6 - octave)), ch = std::max(2, h >> (6 - octave));
      cv::Mat small(ch, cw, CV_32F);
      rng.fill(small, cv::RNG::NORMAL, 0.0, 0.08);
      cv::Mat up;
      cv::resize(small, up, cv::Size(w, h), 0, 0, cv::INTER_CUBIC);
      acc += up;
    }
    cv::min(cv::max(acc, 0.02), 0.98, texture_);
  }

  double focal_mm_, f_number_, pitch_mm_, sensor_offset_mm_, depth_m_;
  cv::Mat texture_;
};

}  // namespace

std::shared_ptr<RigRenderer> make_rig_renderer(const nlohmann::json& rig) {
  return std::make_shared<SimpleRenderer>(rig);
}

}  // namespace psfcam::sim
