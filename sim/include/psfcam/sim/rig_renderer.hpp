#pragma once
// The seam between the simulator and the mock drivers: the mock camera asks a RigRenderer for each
// frame, given the optical state the mock focus actuator, LCoS and diffuser were in during exposure.

#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

namespace psfcam::sim {

struct OpticalState {
  // Actuator position (mm, actuator frame) at the start and the end of the exposure; the renderer
  // integrates the focus change in between (a sweep moves during exposure).
  double focus_start_mm = 0.0;
  double focus_end_mm = 0.0;
  // LCoS pattern shown during the exposure (CV_32FC1 in [0,1]); empty = the lens's open aperture.
  cv::Mat aperture;
  int aperture_slot = -1;
  bool diffuser_in = false;
  double exposure_us = 5000.0;
  double gain_db = 0.0;
  std::uint64_t frame_index = 0;       // frames since acquisition start (drives motion / shake)
  std::int64_t exposure_start_ns = 0;  // CLOCK_MONOTONIC
  int width = 1280;
  int height = 1024;
  int bit_depth = 12;
};

class RigRenderer {
 public:
  virtual ~RigRenderer() = default;
  // CV_16UC1 frame of state.width × state.height with state.bit_depth significant bits.
  virtual cv::Mat render(const OpticalState& state) = 0;
  // Optional hint: the frames of a planned capture, so the renderer can render ahead or cache.
  virtual void prepare(const std::vector<OpticalState>& /*planned*/) {}
  // Counters: exact renders, frames blended from prepared neighbours, cached images.
  virtual nlohmann::json stats() { return nlohmann::json::object(); }
};

// Build the renderer for a rig profile (its "optics", "sensor" and "scene" sections).
std::shared_ptr<RigRenderer> make_rig_renderer(const nlohmann::json& rig);

}  // namespace psfcam::sim
