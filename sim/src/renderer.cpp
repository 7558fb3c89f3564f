#include "psfcam/sim/renderer.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "psfcam/sim/psf.hpp"

namespace psfcam::sim {
namespace {

// Tent-weight split of a per-pixel coordinate c (inverse depth or diffusion size) over levels
// c0 + l·dc: each pixel gives 1−f to level floor(t) and f to the next, so the levels sum to the
// layer exactly and the blur between two levels is interpolated linearly.
struct TentSplit {
  double c0 = 0, dc = 1;
  int levels = 1;
  void at(double c, int& l, double& f) const {
    const double t = levels == 1 ? 0.0 : std::clamp((c - c0) / dc, 0.0, levels - 1.0);
    l = std::min(levels - 2 < 0 ? 0 : levels - 2, static_cast<int>(std::floor(t)));
    f = levels == 1 ? 0.0 : t - l;
  }
};

TentSplit make_split(double lo, double hi, double step, int max_levels) {
  TentSplit s;
  s.c0 = lo;
  if (!(hi - lo > 1e-12)) return s;
  s.levels = static_cast<int>(std::ceil((hi - lo) / step)) + 1;
  if (s.levels > max_levels) s.levels = std::max(2, max_levels);
  s.dc = (hi - lo) / (s.levels - 1);
  return s;
}

}  // namespace

RenderSettings render_settings_from_json(const nlohmann::json& p) {
  RenderSettings s;
  auto num = [&](const char* key, double& v, double lo) {
    if (!p.contains(key)) return;
    if (!p[key].is_number() || p[key].get<double>() < lo)
      throw SimError(key, "expected a number >= " + std::to_string(lo));
    v = p[key].get<double>();
  };
  num("level_step_px", s.level_step_px, 0.01);
  num("diffusion_level_step_px", s.diffusion_level_step_px, 0.01);
  double levels = s.max_levels;
  num("max_levels", levels, 1);
  s.max_levels = static_cast<int>(levels);
  num("diffuser_transmittance", s.diffuser_transmittance, 0.0);
  num("diffuser_veil", s.diffuser_veil, 0.0);
  return s;
}

SceneRenderer::SceneRenderer(Scene scene, RigOptics optics, RenderSettings settings)
    : scene_(std::move(scene)), optics_(optics), settings_(settings) {
  if (scene_.layers.empty()) throw SimError("scene", "a scene needs at least one layer");
}

SceneRenderer::LayerAtFrame SceneRenderer::layer_at(const Layer& layer, std::uint64_t frame_index) const {
  LayerAtFrame out{layer.radiance, layer.alpha, layer.depth_mm, layer.constant_depth_mm};
  if (!layer.moves() || frame_index == 0) return out;
  const double t = static_cast<double>(frame_index);
  out.constant_depth_mm = std::max(optics_.focal_length_mm * 1.05,
                                   layer.constant_depth_mm + t * layer.depth_velocity_mm_per_frame);
  if (!out.depth_mm.empty()) out.depth_mm = out.depth_mm + t * layer.depth_velocity_mm_per_frame;
  if (layer.velocity_px_per_frame.x != 0.0 || layer.velocity_px_per_frame.y != 0.0) {
    const cv::Matx23d m(1, 0, t * layer.velocity_px_per_frame.x, 0, 1, t * layer.velocity_px_per_frame.y);
    cv::warpAffine(layer.radiance, out.radiance, m, layer.radiance.size(), cv::INTER_LINEAR,
                   cv::BORDER_CONSTANT);
    cv::warpAffine(layer.alpha, out.alpha, m, layer.alpha.size(), cv::INTER_LINEAR, cv::BORDER_CONSTANT);
    if (!out.depth_mm.empty())
      cv::warpAffine(out.depth_mm, out.depth_mm, m, out.depth_mm.size(), cv::INTER_NEAREST,
                     cv::BORDER_REPLICATE);
  }
  return out;
}

SceneRenderer::Levels SceneRenderer::lens_levels(const LayerAtFrame& layer) const {
  Levels levels;
  cv::Mat covered = layer.alpha > 0.0f;
  const cv::Rect box = cv::boundingRect(covered);
  if (box.empty()) return levels;
  if (layer.depth_mm.empty()) {
    Level l;
    l.roi = box;
    const cv::Mat planes[] = {layer.radiance(box).mul(layer.alpha(box)), layer.alpha(box).clone()};
    cv::merge(planes, 2, l.packed);
    l.depth_mm = layer.constant_depth_mm;
    levels.push_back(std::move(l));
    return levels;
  }
  // Levels even in inverse depth, where the blur is linear: |db/d(1/z)| = A·u/pitch.
  double zmin, zmax;
  cv::minMaxLoc(layer.depth_mm, &zmin, &zmax, nullptr, nullptr, covered);
  const double u = image_distance_mm(optics_.focal_length_mm, zmin) * 1.05;
  const double blur_per_diopter_mm = optics_.aperture_mm() * u / optics_.pixel_pitch_mm();
  const TentSplit split =
      make_split(1.0 / zmax, 1.0 / zmin, settings_.level_step_px / blur_per_diopter_mm, settings_.max_levels);
  std::vector<cv::Rect> boxes(static_cast<std::size_t>(split.levels));
  std::vector<bool> used(boxes.size(), false);
  auto grow = [&](int l, int x, int y) {
    auto& b = boxes[static_cast<std::size_t>(l)];
    if (!used[static_cast<std::size_t>(l)]) {
      b = cv::Rect(x, y, 1, 1);
      used[static_cast<std::size_t>(l)] = true;
    } else {
      b |= cv::Rect(x, y, 1, 1);
    }
  };
  for (int y = box.y; y < box.br().y; ++y) {
    const float* a = layer.alpha.ptr<float>(y);
    const float* d = layer.depth_mm.ptr<float>(y);
    for (int x = box.x; x < box.br().x; ++x) {
      if (a[x] <= 0.0f) continue;
      int l;
      double f;
      split.at(1.0 / d[x], l, f);
      if (f < 1.0) grow(l, x, y);
      if (f > 0.0) grow(l + 1, x, y);
    }
  }
  levels.resize(boxes.size());
  for (std::size_t i = 0; i < boxes.size(); ++i) {
    levels[i].roi = used[i] ? boxes[i] : cv::Rect();
    if (used[i]) levels[i].packed = cv::Mat(boxes[i].size(), CV_32FC2, cv::Scalar::all(0));
    levels[i].depth_mm = 1.0 / (split.c0 + static_cast<double>(i) * split.dc);
  }
  for (int y = box.y; y < box.br().y; ++y) {
    const float* a = layer.alpha.ptr<float>(y);
    const float* d = layer.depth_mm.ptr<float>(y);
    const float* r = layer.radiance.ptr<float>(y);
    for (int x = box.x; x < box.br().x; ++x) {
      if (a[x] <= 0.0f) continue;
      int l;
      double f;
      split.at(1.0 / d[x], l, f);
      for (int k = 0; k < 2; ++k) {
        const double w = k == 0 ? 1.0 - f : f;
        if (w <= 0.0) continue;
        auto& lv = levels[static_cast<std::size_t>(l + k)];
        auto& px = lv.packed.at<cv::Vec2f>(y - lv.roi.y, x - lv.roi.x);
        px[0] += static_cast<float>(r[x] * a[x] * w);
        px[1] += static_cast<float>(a[x] * w);
      }
    }
  }
  levels.erase(std::remove_if(levels.begin(), levels.end(), [](const Level& l) { return l.packed.empty(); }),
               levels.end());
  return levels;
}

cv::Mat SceneRenderer::cos2_alpha_canvas(double lens_sensor_mm) const {
  const cv::Size c = scene_.canvas_size();
  cv::Mat out(c, CV_32F);
  const double cx = scene_.margin_px + (scene_.frame_size.width - 1) / 2.0;
  const double cy = scene_.margin_px + (scene_.frame_size.height - 1) / 2.0;
  const double k = optics_.pixel_pitch_mm() / lens_sensor_mm;
  for (int y = 0; y < c.height; ++y) {
    float* o = out.ptr<float>(y);
    for (int x = 0; x < c.width; ++x) {
      const double tan_a = std::hypot(x - cx, y - cy) * k;
      o[x] = static_cast<float>(1.0 / (1.0 + tan_a * tan_a));
    }
  }
  return out;
}

SceneRenderer::Levels SceneRenderer::diffuser_levels(const LayerAtFrame& layer, double lens_sensor_mm) const {
  Levels levels;
  cv::Mat covered = layer.alpha > 0.0f;
  const cv::Rect box = cv::boundingRect(covered);
  if (box.empty()) return levels;
  const cv::Mat cos2 = cos2_alpha_canvas(lens_sensor_mm);
  const double u_diff = optics_.diffuser_distance_mm;
  auto depth_at = [&](int x, int y) {
    return layer.depth_mm.empty() ? layer.constant_depth_mm
                                  : static_cast<double>(layer.depth_mm.at<float>(y, x));
  };
  cv::Mat r_map(layer.alpha.size(), CV_32F, cv::Scalar(0));
  double rmin = std::numeric_limits<double>::infinity(), rmax = 0.0;
  for (int y = box.y; y < box.br().y; ++y)
    for (int x = box.x; x < box.br().x; ++x) {
      if (layer.alpha.at<float>(y, x) <= 0.0f) continue;
      const double r =
          diffusion_radius_px(optics_, lens_sensor_mm, depth_at(x, y) - u_diff, cos2.at<float>(y, x));
      r_map.at<float>(y, x) = static_cast<float>(r);
      rmin = std::min(rmin, r);
      rmax = std::max(rmax, r);
    }
  const TentSplit split = make_split(rmin, rmax, settings_.diffusion_level_step_px, settings_.max_levels);
  levels.resize(static_cast<std::size_t>(split.levels));
  std::vector<double> wq(levels.size(), 0.0), wsum(levels.size(), 0.0);
  for (auto& l : levels) {
    l.roi = box;
    l.packed = cv::Mat(box.size(), CV_32FC2, cv::Scalar::all(0));
  }
  for (int y = box.y; y < box.br().y; ++y)
    for (int x = box.x; x < box.br().x; ++x) {
      const float a = layer.alpha.at<float>(y, x);
      if (a <= 0.0f) continue;
      int l;
      double f;
      split.at(r_map.at<float>(y, x), l, f);
      for (int k = 0; k < 2; ++k) {
        const double w = k == 0 ? 1.0 - f : f;
        if (w <= 0.0) continue;
        const auto i = static_cast<std::size_t>(l + k);
        auto& px = levels[i].packed.at<cv::Vec2f>(y - box.y, x - box.x);
        px[0] += static_cast<float>(layer.radiance.at<float>(y, x) * a * w);
        px[1] += static_cast<float>(a * w);
        wq[i] += w / depth_at(x, y);
        wsum[i] += w;
      }
    }
  Levels kept;
  for (std::size_t i = 0; i < levels.size(); ++i) {
    if (wsum[i] <= 0.0) continue;
    levels[i].r_px = split.c0 + static_cast<double>(i) * split.dc;
    levels[i].depth_mm = wsum[i] / wq[i];
    // Shrink the region to the level's support.
    cv::Mat a;
    cv::extractChannel(levels[i].packed, a, 1);
    const cv::Rect sub = cv::boundingRect(a > 0.0f);
    levels[i].packed = levels[i].packed(sub).clone();
    levels[i].roi = cv::Rect(box.x + sub.x, box.y + sub.y, sub.width, sub.height);
    kept.push_back(std::move(levels[i]));
  }
  return kept;
}

const SceneRenderer::Levels& SceneRenderer::cached_levels(std::size_t i, const OpticalState& state) {
  const Layer& layer = scene_.layers[i];
  const double u_mid = optics_.lens_sensor_mm(0.5 * (state.focus_start_mm + state.focus_end_mm));
  const bool diffused = state.diffuser_in && optics_.has_diffuser;
  const long long u_key = diffused ? std::llround(u_mid * 1e3) : 0;
  const long long frame_key = layer.moves() ? static_cast<long long>(state.frame_index) : -1;
  std::lock_guard lk(level_mutex_);
  auto key = std::make_tuple(i, diffused, u_key * 1000003LL + frame_key);
  if (layer.moves()) {
    // Moving layers change every frame: keep only the newest frame's levels.
    for (auto it = level_cache_.begin(); it != level_cache_.end();)
      it = (std::get<0>(it->first) == i && it->first != key) ? level_cache_.erase(it) : std::next(it);
  }
  auto it = level_cache_.find(key);
  if (it != level_cache_.end()) return it->second;
  const LayerAtFrame at = layer_at(layer, state.frame_index);
  return level_cache_[key] = diffused ? diffuser_levels(at, u_mid) : lens_levels(at);
}

cv::Matx23d SceneRenderer::frame_transform(const OpticalState& state) const {
  cv::Matx23d m = scene_.shake_transform(state.frame_index);
  const double scale = 1.0 + optics_.breathing_per_mm * 0.5 * (state.focus_start_mm + state.focus_end_mm);
  if (scale != 1.0) {
    const double cx = scene_.margin_px + scene_.frame_size.width / 2.0,
                 cy = scene_.margin_px + scene_.frame_size.height / 2.0;
    const cv::Matx33d s(scale, 0, cx * (1 - scale), 0, scale, cy * (1 - scale), 0, 0, 1);
    const cv::Matx33d m3(m(0, 0), m(0, 1), m(0, 2), m(1, 0), m(1, 1), m(1, 2), 0, 0, 1);
    const cv::Matx33d c = m3 * s;
    m = cv::Matx23d(c(0, 0), c(0, 1), c(0, 2), c(1, 0), c(1, 1), c(1, 2));
  }
  return m;
}

cv::Mat SceneRenderer::to_frame(const cv::Mat& canvas_image, const OpticalState& state,
                                int interpolation) const {
  const cv::Matx23d m = frame_transform(state);
  const cv::Rect frame(scene_.margin_px, scene_.margin_px, scene_.frame_size.width, scene_.frame_size.height);
  if (m == cv::Matx23d(1, 0, 0, 0, 1, 0)) return canvas_image(frame).clone();
  cv::Mat warped;
  cv::warpAffine(canvas_image, warped, m, canvas_image.size(), interpolation, cv::BORDER_REPLICATE);
  return warped(frame).clone();
}

cv::Mat SceneRenderer::render_signal(const OpticalState& state) {
  if (state.width != scene_.frame_size.width || state.height != scene_.frame_size.height)
    throw SimError("state.width", "frame size differs from the scene's (" +
                                      std::to_string(scene_.frame_size.width) + "x" +
                                      std::to_string(scene_.frame_size.height) + ")");
  const cv::Mat transmittance =
      lcos_transmittance(state.aperture, optics_.lcos_fill_factor, optics_.lcos_contrast);
  const bool diffused = state.diffuser_in && optics_.has_diffuser;
  const cv::Size canvas = scene_.canvas_size();
  cv::Mat image(canvas, CV_32F, cv::Scalar(0));
  int level_count = 0;
  for (std::size_t i = 0; i < scene_.layers.size(); ++i) {
    const Levels& levels = cached_levels(i, state);
    cv::Mat acc(canvas, CV_32FC2, cv::Scalar::all(0));
    for (const Level& lv : levels) {
      const double b0 = signed_blur_px(optics_, state.focus_start_mm, lv.depth_mm);
      const double b1 = signed_blur_px(optics_, state.focus_end_mm, lv.depth_mm);
      cv::Mat psf = defocus_psf(transmittance, b0, b1);
      if (diffused) psf = convolve_kernels(psf, diffusion_kernel(optics_.diffuser_profile, lv.r_px));
      convolve_add(lv.packed, psf, lv.roi.tl(), acc);
    }
    level_count += static_cast<int>(levels.size());
    cv::Mat planes[2];
    cv::split(acc, planes);
    cv::min(cv::max(planes[1], 0.0), 1.0, planes[1]);
    // Far to near "over": I ← I·(1 − α⊗k) + (T·α)⊗k.
    image = image.mul(1.0 - planes[1]) + planes[0];
  }
  last_levels_ = level_count;
  if (optics_.has_aberration()) {
    // The lens is the last element before the sensor: its own PSF applies to everything that
    // reaches it, diffused or not (prop. 5.2.2). filter2D correlates, so flip the kernel.
    cv::Mat k;
    cv::flip(lens_aberration_kernel(optics_), k, -1);
    cv::filter2D(image, image, CV_32F, k, cv::Point(-1, -1), 0.0, cv::BORDER_REPLICATE);
  }
  double gain = aperture_throughput(transmittance);
  double offset = 0.0;
  if (diffused) {
    offset = settings_.diffuser_veil * gain;
    gain *= settings_.diffuser_transmittance;
  }
  image.convertTo(image, CV_32F, gain, offset);
  return to_frame(image, state, cv::INTER_CUBIC);
}

FrameTruth SceneRenderer::truth(const OpticalState& state) const {
  const cv::Size canvas = scene_.canvas_size();
  cv::Mat sharp(canvas, CV_32F, cv::Scalar(0)), depth(canvas, CV_32F, cv::Scalar(0));
  for (const Layer& layer : scene_.layers) {
    const LayerAtFrame at = layer_at(layer, state.frame_index);
    sharp = sharp.mul(1.0 - at.alpha) + at.radiance.mul(at.alpha);
    const cv::Mat visible = at.alpha >= 0.5f;
    if (at.depth_mm.empty())
      depth.setTo(at.constant_depth_mm, visible);
    else
      at.depth_mm.copyTo(depth, visible);
  }
  const double pos_mid = 0.5 * (state.focus_start_mm + state.focus_end_mm);
  const bool diffused = state.diffuser_in && optics_.has_diffuser;
  cv::Mat blur(canvas, CV_32F), diffusion;
  const cv::Mat cos2 = diffused ? cos2_alpha_canvas(optics_.lens_sensor_mm(pos_mid)) : cv::Mat();
  if (diffused) diffusion = cv::Mat(canvas, CV_32F);
  for (int y = 0; y < canvas.height; ++y)
    for (int x = 0; x < canvas.width; ++x) {
      const double z = depth.at<float>(y, x);
      if (!(z > optics_.focal_length_mm)) {
        blur.at<float>(y, x) = std::numeric_limits<float>::quiet_NaN();
        if (diffused) diffusion.at<float>(y, x) = std::numeric_limits<float>::quiet_NaN();
        continue;
      }
      blur.at<float>(y, x) = static_cast<float>(signed_blur_px(optics_, pos_mid, z));
      if (diffused)
        diffusion.at<float>(y, x) =
            static_cast<float>(diffusion_radius_px(optics_, optics_.lens_sensor_mm(pos_mid),
                                                   z - optics_.diffuser_distance_mm, cos2.at<float>(y, x)));
    }
  depth.setTo(std::numeric_limits<float>::quiet_NaN(), depth <= 0.0f);
  FrameTruth t;
  t.sharp = to_frame(sharp, state, cv::INTER_LINEAR);
  t.depth_mm = to_frame(depth, state, cv::INTER_NEAREST);
  t.blur_px = to_frame(blur, state, cv::INTER_NEAREST);
  if (diffused) t.diffusion_px = to_frame(diffusion, state, cv::INTER_NEAREST);
  return t;
}

}  // namespace psfcam::sim
