// The focal-sweep pipeline on the rig simulator's scenes with ground truth (the scenes and size of
// tests/unit/pipeline_sweep/sweep_simulator_test.cpp): eq 6.16 with today's defaults, returning
// eq 6.13's image instead of the composite (aif_compose=blend), without the wide local pass
// (edge_local_wide), without both local edge passes, without the index refinements (fill_refine, edge_refine
// and with it both local passes, index_median), with the absolute difference, one tier of weights and no
// evidence check (the rest as the defaults), and the DoG baseline, each scored by
// tests/support/sweep_scene_score.hpp and timed; and the PSNR of two oracle composites (each pixel from the
// blend of the frames around its true index, or from the frame nearest it). Writes OUT/scenes.json and
// OUT/scenes.md; bench/sweep_scenes_plot.py draws OUT/scenes.png. Run on demand (not by make bench):
//   build/release/bench/sweep_scenes docs/results/sweep
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "psfcam/pipeline/stack_io.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"
#include "psfcam/sim/simulate.hpp"
#include "sweep_scene_score.hpp"

namespace sw = psfcam::pipeline::sweep;

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: %s OUT_DIR\n", argv[0]);
    return 2;
  }
  const std::string out = argv[1];
  struct Scene {
    std::string label, name;
    nlohmann::json params;
  };
  const std::vector<Scene> scenes = {
      {"staircase, strong texture", "staircase", {{"texture", "strong"}}},
      {"staircase, strong, 1.5 px/frame shake", "staircase", {{"texture", "strong"}, {"shake_px", 1.5}}},
      {"staircase, weak texture", "staircase", {{"texture", "weak"}}},
      {"cards (occlusion edges)", "cards", nlohmann::json::object()},
      {"halo (highlights)", "highlights", nlohmann::json::object()},
      {"moving balls", "balls", nlohmann::json::object()},
  };
  struct Method {
    std::string label;
    nlohmann::json params;
  };
  const std::vector<Method> methods = {
      {"zhou (defaults)", nlohmann::json::object()},
      {"zhou, eq 6.13's blend returned", {{"aif_compose", "blend"}}},
      {"zhou, no wide local pass", {{"edge_local_wide", 0}}},
      {"zhou, no local edge passes", {{"edge_local", 0}, {"edge_local_wide", 0}}},
      {"zhou, no index refinements", {{"fill_refine", 0}, {"edge_refine", 0}, {"index_median", 1}}},
      {"zhou absdiff, one tier, no refinements",
       {{"similarity", "absdiff"},
        {"coarse_d", 0},
        {"min_evidence", 0},
        {"fill_refine", 0},
        {"edge_refine", 0},
        {"index_median", 1}}},
      {"dog", {{"method", "dog"}}},
  };
  nlohmann::json rows = nlohmann::json::array();
  std::string md =
      "| scene | method | ±1 all | ±1 textured | all-in-focus PSNR dB | confidence right | confidence wrong "
      "| s |\n"
      "|---|---|---|---|---|---|---|---|\n";
  for (const auto& scene : scenes) {
    nlohmann::json p = scene.params;
    p["width"] = 256;
    p["height"] = 192;
    const auto s = psfcam::sim::simulate(scene.name, "sweep", psfcam::sim::load_rig("sim-voicecoil"), p);
    const int bits = s.meta["rig"]["sensor"].value("bit_depth", 12);
    std::vector<cv::Mat> frames;
    for (const auto& f : s.frames) frames.push_back(psfcam::pipeline::to_unit_grey(f, bits));
    const auto z =
        psfcam::pipeline::focus_distances_from_meta(s.meta, static_cast<int>(frames.size()), "meta.json");
    for (const auto& m : methods) {
      const auto params = sw::parse_sweep_params(m.params);
      const auto t0 = std::chrono::steady_clock::now();
      const sw::SweepResult r = sw::run_sweep(frames, z, params);
      const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      const auto sc = psfcam::sweep_score::score(r, s);
      rows.push_back({{"scene", scene.label},
                      {"method", m.label},
                      {"params", m.params},
                      {"frames", frames.size()},
                      {"within1_all", sc.within1_all},
                      {"within1_textured", sc.within1_textured},
                      {"psnr_db", sc.psnr_db},
                      {"confidence_right", sc.confidence_right},
                      {"confidence_wrong", sc.confidence_wrong},
                      {"seconds", seconds}});
      char line[512];
      std::snprintf(line, sizeof line, "| %s | %s | %.3f | %.3f | %.1f | %.2f | %.2f | %.3f |\n",
                    scene.label.c_str(), m.label.c_str(), sc.within1_all, sc.within1_textured, sc.psnr_db,
                    sc.confidence_right, sc.confidence_wrong, seconds);
      md += line;
      std::fputs(line, stdout);
    }
    // The all-in-focus ceiling of a composite: each pixel from the frames around its true in-focus
    // index (linear between the two), on the reference grid. Static scenes only (a shaken stack
    // would first need the registration the pipeline does).
    if (!scene.params.contains("shake_px")) {
      const int reference = static_cast<int>(frames.size()) / 2;
      const cv::Mat truth = psfcam::sim::in_focus_index_in_frame(s, reference);
      // Two oracles from the true index: the blend of the two frames around it, and the frame
      // nearest it (what compose_at_index does with the estimated index).
      for (const bool nearest : {false, true}) {
        sw::SweepResult oracle;
        oracle.index = truth.clone();
        oracle.all_in_focus = frames[static_cast<std::size_t>(reference)].clone();
        const int last = static_cast<int>(frames.size()) - 1;
        for (int y = 0; y < truth.rows; ++y)
          for (int x = 0; x < truth.cols; ++x) {
            const float t = truth.at<float>(y, x);
            if (std::isnan(t)) continue;
            float& o = oracle.all_in_focus.at<float>(y, x);
            if (nearest) {
              o = frames[static_cast<std::size_t>(std::clamp(static_cast<int>(std::lround(t)), 0, last))]
                      .at<float>(y, x);
              continue;
            }
            const int i0 = std::clamp(static_cast<int>(std::floor(t)), 0, last);
            const int i1 = std::min(i0 + 1, last);
            const float w = std::clamp(t - static_cast<float>(i0), 0.0f, 1.0f);
            o = (1.0f - w) * frames[static_cast<std::size_t>(i0)].at<float>(y, x) +
                w * frames[static_cast<std::size_t>(i1)].at<float>(y, x);
          }
        const auto sc = psfcam::sweep_score::score(oracle, s);
        const std::string label =
            nearest ? "oracle, nearest frame (true index)" : "oracle, blend (true index)";
        rows.push_back({{"scene", scene.label}, {"method", label}, {"psnr_db", sc.psnr_db}});
        char line[512];
        std::snprintf(line, sizeof line, "| %s | %s | — | — | %.1f | — | — | — |\n", scene.label.c_str(),
                      label.c_str(), sc.psnr_db);
        md += line;
        std::fputs(line, stdout);
      }
    }
  }
  std::ofstream(out + "/scenes.json") << rows.dump(1) << "\n";
  std::ofstream(out + "/scenes.md")
      << "# Focal sweep on the simulator's scenes (256×192, sim-voicecoil)\n\n"
         "Generated by `build/release/bench/sweep_scenes docs/results/sweep`; "
         "chart: `bench/sweep_scenes_plot.py`. The oracle rows compose each pixel "
         "from the frames at its true in-focus index (the blend of the two around "
         "it, or the nearest one): the all-in-focus PSNR such a composite of these "
         "frames reaches with a perfect index.\n\n"
      << md;
  return 0;
}
