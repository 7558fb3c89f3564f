#pragma once
// A scene is a stack of layers, far to near. Each layer has a radiance texture, a coverage (alpha)
// and a depth (constant or per pixel), all on a canvas larger than the frame by `margin_px` on every
// side so that light blurred in from outside the field of view is present. Layers may move (in the
// image and in depth) from frame to frame, and the camera may shake (a global per-frame transform).
// A layer that is partly hidden by nearer ones extends behind them (no seams when blurred).

#include <cstdint>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/sim/rig_model.hpp"

namespace psfcam::sim {

struct Layer {
  std::string name;
  cv::Mat radiance;  // CV_32F canvas; 1 = white, > 1 allowed (highlights)
  cv::Mat alpha;     // CV_32F canvas coverage in [0, 1]
  cv::Mat depth_mm;  // CV_32F canvas, mm from the lens (at actuator position 0); empty = constant
  double constant_depth_mm = 1000.0;
  cv::Point2d velocity_px_per_frame{0.0, 0.0};
  double depth_velocity_mm_per_frame = 0.0;

  bool moves() const {
    return velocity_px_per_frame.x != 0.0 || velocity_px_per_frame.y != 0.0 ||
           depth_velocity_mm_per_frame != 0.0;
  }
};

// Hand shake: the camera's pose does a random walk; per frame the image translates by a step of
// std translation_px (each axis) and rotates by a step of std rotation_deg about the frame centre.
struct CameraShake {
  double translation_px = 0.0;
  double rotation_deg = 0.0;
  bool active() const { return translation_px > 0.0 || rotation_deg > 0.0; }
};

struct Scene {
  std::string name;
  cv::Size frame_size;
  int margin_px = 0;
  std::vector<Layer> layers;  // far to near
  CameraShake shake;
  std::uint64_t seed = 0;
  double near_mm = 0.0, far_mm = 0.0;  // depth range of the scene (mm from the lens)
  // Depth-from-diffusion scenes measure their truth depth from the diffuser (U mm from the lens).
  bool relative_to_diffuser = false;
  double diffuser_distance_mm = 0.0;
  nlohmann::json params;  // the scene parameters in force (defaults filled in)

  cv::Size canvas_size() const {
    return {frame_size.width + 2 * margin_px, frame_size.height + 2 * margin_px};
  }
  bool dynamic() const;
  // 2×3 affine map from canvas-rendered frame coordinates to the shaken frame (identity for frame 0).
  cv::Matx23d shake_transform(std::uint64_t frame_index) const;
};

// Built-in scenes (names as listed by scene_names()). `params` (all optional):
//   seed, texture ("strong" | "weak" | "pink" | an image file), near_m, far_m, depth_m,
//   shake_px, shake_deg, margin_px, plus per-scene keys documented in sim/README.md.
// Depth ranges default to the thesis's settings scaled by focal_length/50 mm (staircase 0.8–1.8 m
// for the 50 mm rig).
Scene make_scene(const std::string& name, const nlohmann::json& params, const RigOptics& optics,
                 cv::Size frame_size);
std::vector<std::string> scene_names();

// Default depth range (mm) of a scene for a rig, before near_m/far_m overrides.
std::pair<double, double> default_depth_range_mm(const std::string& name, const RigOptics& optics);

}  // namespace psfcam::sim
