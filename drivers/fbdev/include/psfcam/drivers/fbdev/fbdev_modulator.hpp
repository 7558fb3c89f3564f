#pragma once
// LCoS aperture driven as a framebuffer: the panel is a second display; a pattern is a grey image.
//
// Rig profile entry:
//   "aperture": {"backend": "fbdev", "device": "/dev/fb1"}          geometry from FBIOGET_VSCREENINFO
//   "aperture": {"backend": "fbdev", "device": "/var/lib/psfcamd/lcos.raw",
//                "width": 1024, "height": 768, "bits_per_pixel": 8}   a plain file (tests, dry runs)
//   optional: "region": [x, y, w, h] (where the aperture sits on the panel; default: all of it),
//             "slots", "max_rate_hz", "switch_latency_ms", "fill_factor", "contrast",
//             "gamma" (grey level = 255·t^(1/gamma); 1 = linear), "create" (make the file if missing).

#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/drivers/aperture_modulator.hpp"

namespace psfcam::drivers::fbdev {

struct PanelGeometry {
  int width = 0, height = 0;
  int bits_per_pixel = 8;  // 8 (grey), 16 (RGB565), 24 (RGB888), 32 (XRGB8888)
  int stride_bytes = 0;    // bytes per line (framebuffers may pad lines)
  bool real_framebuffer = false;
};

// Renders a CV_32FC1 transmittance pattern (any size) into the panel's pixel bytes: resampled into
// `region` (nearest neighbour when enlarging, so binary codes stay binary; area when shrinking),
// grey level 255·t^(1/gamma), black outside the region. Throws std::invalid_argument on a bad pattern.
std::vector<std::uint8_t> render_panel(const cv::Mat& pattern, const PanelGeometry& panel,
                                       const cv::Rect& region, double gamma);

std::unique_ptr<ApertureModulator> make_fbdev_modulator(const std::string& name, const nlohmann::json& cfg);

}  // namespace psfcam::drivers::fbdev
