#pragma once
// The coded_pair and coded_single pipelines on images in memory, writing their results into a
// folder. run_coded_pair_session / run_coded_single_session (session_runner.hpp) read a session
// and call these; `psfcam process coded-pair|coded-single` builds the inputs from files.
//
// coded_pair params: blur_range ("MIN:MAX" px, required), noise_model (same_sigma|shot|read,
//   default shot: how image B's noise follows from its light), window_px (21), max_hypotheses (60),
//   coarse_step_px (1, or "auto": the spacing the pair resolves, pair_spacing.hpp), fine_step_px
//   (0.5), register (true), prior_scale (auto), prior_alpha (auto). When A and B were focused at
//   different distances (two focal planes) the hypothesis stays A's blur and B's follows from the
//   rig's lens (two_focus_blur_map); the rig's optics are then required.
// coded_single params: blur_px (known blur) or blur_range + hypotheses (20) for a search,
//   method (wiener|wiener_scalar|rl), lambda (scalar Wiener), rl_iterations (30).

#include <atomic>
#include <filesystem>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <string>

namespace psfcam::pipeline::coded {

struct CodedInput {
  cv::Mat image;          // CV_32FC1 0..1
  cv::Mat transmittance;  // effective pattern
  std::string pattern_id;
};

struct CodedRunContext {
  nlohmann::json params = nlohmann::json::object();
  nlohmann::json rig;                        // may be null: then no depth.tif
  std::optional<double> focus_distance_m;    // image A's; needed with the rig for depth.tif
  std::optional<double> focus_distance_b_m;  // image B's (coded_pair); unset = A's
  double sigma = 0.005;                      // image A's noise
  std::string sigma_source = "default";
  nlohmann::json light_model;
  std::function<void(double, const std::string&)> progress;
  const std::atomic<bool>* cancel = nullptr;
};

nlohmann::json run_coded_pair(const CodedInput& a, const CodedInput& b, const CodedRunContext& ctx,
                              const std::filesystem::path& out_dir);

nlohmann::json run_coded_single(const CodedInput& input, const CodedRunContext& ctx,
                                const std::filesystem::path& out_dir);

}  // namespace psfcam::pipeline::coded
