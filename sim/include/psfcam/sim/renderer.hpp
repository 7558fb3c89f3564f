#pragma once
// Forward rendering of a scene for one optical state (thesis image formation, made stricter than
// the pipeline's models — no "inverse crime"):
//  - every layer is split into depth levels with linear (tent) weights in inverse depth, where blur
//    is linear; each level is blurred by its own area-sampled PSF, so a continuous depth map is
//    rendered without staircase artefacts;
//  - layers are composited far to near with their blurred alpha: I ← I·(1 − α⊗k) + (T·α)⊗k, so an
//    occluder's blur spreads over the background and not the reverse;
//  - the PSF is the aperture transmittance scaled to the signed blur, integrated over the focus
//    change during the exposure; with the diffuser in, it is convolved with the diffusion kernel
//    of eq 5.3 at each pixel's own depth and field angle (PSF = L ⊗ D, prop. 5.2.2).

#include <map>
#include <memory>
#include <mutex>
#include <opencv2/core.hpp>
#include <tuple>
#include <vector>

#include "psfcam/sim/rig_model.hpp"
#include "psfcam/sim/rig_renderer.hpp"
#include "psfcam/sim/scene.hpp"

namespace psfcam::sim {

struct RenderSettings {
  double level_step_px = 1.0;            // max blur change between lens depth levels
  double diffusion_level_step_px = 0.2;  // max diffusion-size change between diffuser depth levels
  int max_levels = 128;
  double diffuser_transmittance = 0.9;  // F' = a·F + b with the diffuser in (thesis ch. 5)
  double diffuser_veil = 0.0;           // b: light the diffuser reflects back into the lens
};

// Settings from scene/simulation parameters (keys level_step_px, diffusion_level_step_px,
// max_levels, diffuser_transmittance, diffuser_veil); absent keys keep the defaults.
RenderSettings render_settings_from_json(const nlohmann::json& params);

// Ground truth for one frame, in frame coordinates (after shake / breathing).
struct FrameTruth {
  cv::Mat sharp;     // CV_32F radiance of the visible surfaces, no blur, no noise
  cv::Mat depth_mm;  // CV_32F depth of the visible surface, mm from the lens
  cv::Mat blur_px;   // CV_32F signed blur diameter at mid-exposure (px)
  cv::Mat
      diffusion_px;  // CV_32F diffusion size r (eq 5.3) of the visible surface; empty if the diffuser is out
};

class SceneRenderer {
 public:
  SceneRenderer(Scene scene, RigOptics optics, RenderSettings settings = {});

  const Scene& scene() const { return scene_; }
  const RigOptics& optics() const { return optics_; }
  const RenderSettings& settings() const { return settings_; }

  // Expected signal (CV_32F, frame size): radiance through the aperture relative to a white
  // surface seen through the open lens; includes the aperture's light throughput and the diffuser.
  cv::Mat render_signal(const OpticalState& state);
  FrameTruth truth(const OpticalState& state) const;

  // Number of depth levels the last render_signal used (for reports and benchmarks).
  int last_level_count() const { return last_levels_; }

 private:
  struct Level {
    cv::Rect roi;       // canvas region holding the level's weighted content
    cv::Mat packed;     // CV_32FC2: (radiance·alpha·w, alpha·w) over roi
    double depth_mm;    // depth used for the lens PSF (weighted mean for diffuser levels)
    double r_px = 0.0;  // diffusion size (diffuser levels)
  };
  using Levels = std::vector<Level>;

  struct LayerAtFrame {
    cv::Mat radiance, alpha, depth_mm;  // depth_mm empty = constant
    double constant_depth_mm;
  };
  LayerAtFrame layer_at(const Layer& layer, std::uint64_t frame_index) const;
  Levels lens_levels(const LayerAtFrame& layer) const;
  Levels diffuser_levels(const LayerAtFrame& layer, double lens_sensor_mm) const;
  const Levels& cached_levels(std::size_t layer_index, const OpticalState& state);
  cv::Matx23d frame_transform(const OpticalState& state) const;
  cv::Mat to_frame(const cv::Mat& canvas_image, const OpticalState& state, int interpolation) const;
  cv::Mat cos2_alpha_canvas(double lens_sensor_mm) const;

  Scene scene_;
  RigOptics optics_;
  RenderSettings settings_;
  std::map<std::tuple<std::size_t, bool, long long>, Levels> level_cache_;
  std::mutex level_mutex_;
  int last_levels_ = 0;
};

}  // namespace psfcam::sim
