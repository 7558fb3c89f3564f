#pragma once
// Simulated capture sessions: a built-in scene, a capture mode and a rig profile in, a session
// folder (docs/session-format.md: frames.tif, meta.json, truth/) out. This is what
// `psfcam simulate` runs, and what accuracy tests call to make their input in-process:
//
//   auto rig = psfcam::sim::load_rig("sim-lcos");
//   auto s = psfcam::sim::simulate("staircase", "coded_pair", rig, {{"width", 256}, {"height", 192}});
//   // s.frames[i] (CV_16UC1), s.depth[0] (float32 m), s.blur_px[i], s.meta, s.truth ...
//   psfcam::sim::write_session(s, dir);   // or simulate_session(...) to do both
//
// Parameters (all optional) are listed in sim/README.md; scene parameters (seed, texture, near_m,
// far_m, shake_px ...) go in the same object.

#include <filesystem>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace psfcam::sim {

struct SimulatedSession {
  std::string scene, mode;
  nlohmann::json meta;           // meta.json
  nlohmann::json truth;          // truth/truth.json
  std::vector<cv::Mat> frames;   // CV_16UC1, one per frame
  std::vector<cv::Mat> signal;   // CV_32F noise-free expected frames (1 = white, open lens)
  std::vector<cv::Mat> sharp;    // CV_32F 0..1+; one page, or one per frame if the scene moves
  std::vector<cv::Mat> depth;    // CV_32F metres (mm from the diffuser for diffusion scenes); pages as sharp
  std::vector<cv::Mat> blur_px;  // CV_32F signed blur at mid-exposure, one per frame
  std::vector<cv::Mat> diffusion_px;  // CV_32F diffusion size r (eq 5.3) for each diffuser-in frame
  cv::Mat index;                      // sweeps: CV_32F in-focus frame index (fractional), NaN outside
};

using ProgressFn = std::function<void(int frames_done, int frames_total)>;

// modes: "sweep", "coded_pair", "coded_single", "diffusion_pair". Throws SimError naming the field.
SimulatedSession simulate(const std::string& scene, const std::string& mode, const nlohmann::json& rig,
                          const nlohmann::json& params = nlohmann::json::object(),
                          const ProgressFn& progress = {});

// A sweep's in-focus frame index on the pixel grid of frame `reference`: every frame's blur map is
// carried onto that frame's pixels through the camera-shake transforms before the zero crossing
// is found, so each pixel follows one scene point through the sweep. `index` is the same map on
// each frame's own grid, which under shake mixes scene points; a stabilised result lives on the
// reference frame's grid and is scored against this one. Equal to `index` without shake.
cv::Mat in_focus_index_in_frame(const SimulatedSession& session, int reference);

// Writes frames.tif, meta.json and truth/ (sharp.tif, depth.tif, blur.tif, index.tif for sweeps,
// diffusion.tif for diffuser frames, truth.json) atomically into out_dir (created if missing).
void write_session(const SimulatedSession& session, const std::filesystem::path& out_dir);

// simulate + write_session; returns {"dir", "meta", "truth"}.
nlohmann::json simulate_session(const std::string& scene, const std::string& mode, const nlohmann::json& rig,
                                const nlohmann::json& params, const std::filesystem::path& out_dir,
                                const ProgressFn& progress = {});

// A rig profile by file path, or by name ("sim-lcos") looked up in $PSFCAM_RIG_DIR, then the
// source tree's config/rigs/ and sim/rigs/, then /etc/psfcam/rigs. Throws SimError("rig", ...).
nlohmann::json load_rig(const std::string& name_or_path);
// The rig a mode uses when none is given: sweep → sim-voicecoil, the others → sim-lcos.
std::string default_rig_name(const std::string& mode);

std::vector<std::string> mode_names();

}  // namespace psfcam::sim
