#pragma once
// The aperture jobs as the daemon and the CLI run them: JSON parameters in, JSON results out.
// Bad parameters throw PipelineError naming the field.
//
// evaluate_apertures params:
//   {"patterns": ["circular", "levin2007", "path/to/p.json", ...],   (required)
//    "sigma": 0.005, "blur_px": 26, "grid": 64, "noise_model": "same_sigma"|"shot"|"read",
//    "lcos": false, "pair": false, "pair_blur_px": 15, "slices": false}
//   → {"results": [{"id", "R", "rmse", "open_fraction", ...}], "criterion": {...},
//      "pairs": [...] when "pair": true and two patterns are given}
// optimize_aperture params:
//   {"sigma": 0.005, "pair": false, "seed": 1, "threads": 2, "grid_n": 13, "population": 4000,
//    "keep": 400, "crossover": 0.2, "mutation": 0.05, "generations": 80, "blur_px", "grid",
//    "noise_model", "lcos", "out": "file.json" (optional: also writes .json + .png),
//    "refine_grids": [22, 33], "refine_iterations": 40,
//    "search": "genetic"|"random_linear"|"random" (single apertures: the fig 3.2 baseline and
//    independent random patterns, both at the genetic search's budget),
//    "patience": 400 (random_linear: failed flips before a restart)}
//   → {"pattern": [[...]], "R", "curve": [best so far per generation],
//      "curve_evaluations": [cumulative evaluations], "evaluations", "seconds", ...}

#include <atomic>
#include <filesystem>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "psfcam/optics/aperture.hpp"

namespace psfcam::pipeline {

nlohmann::json evaluate_apertures(const nlohmann::json& params);
// The same for patterns the caller has loaded (params["patterns"] is then not read): the daemon
// reads client-named files itself, confined to its allowed folders.
nlohmann::json evaluate_apertures(const nlohmann::json& params,
                                  const std::vector<optics::AperturePattern>& patterns);

// progress(fraction 0..1, {"generation", "evaluations", "best"}) after each generation.
nlohmann::json optimize_aperture(const nlohmann::json& params,
                                 std::function<void(double, const nlohmann::json&)> progress,
                                 const std::atomic<bool>* cancel);

// The bank pattern (config/apertures/index.json) optimised for the σ nearest to `sigma` on a
// log scale. Returns the path of its .json file. Throws PipelineError("bank_dir", ...) when the
// bank is missing or empty.
std::filesystem::path select_bank_pattern(double sigma, const std::filesystem::path& bank_dir);

// Noise σ at a gain from the rig profile's sensor.noise_calibration table
// ([{"gain_db", "sigma"}, ...]): log-linear interpolation (log σ linear in dB), clamped at the
// table's ends. Throws PipelineError("sensor.noise_calibration", ...) on a bad table.
double sigma_from_gain(const nlohmann::json& noise_calibration, double gain_db);

}  // namespace psfcam::pipeline
