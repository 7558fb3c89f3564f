// The thesis's staircase comparison (§4.4.1, Table 1) at a chosen size: the optimised coded pair,
// the circular pair (ratio 1.5, focused at the nearest point) and two focal planes, on the strong
// and the weak (wood) texture, under the thesis's noise protocol and the simulator's physical one.
// Set-up and scoring: tests/support/staircase_experiment.hpp.
//
//   coded_staircase [--width=640] [--height=480] [--seed=3] [--markdown=FILE] [--data=FILE.json]
//                   [--only=thesis,thesis_fitted_prior,...] [--register]
//
// Prints the table; --markdown writes it with the set-up (docs/results/coded/staircase.md);
// --data writes the scores and one column of every depth map (bench/coded_staircase_plot.py).
// Not one of `make bench`'s *_bench programs: it is an accuracy table, run on demand.
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>

#include "staircase_experiment.hpp"

namespace st = psfcam::testing::staircase;

namespace {

// The fixed prior of the "default prior" rows: the pipeline's 1/f² prior scale for images of std ≈ 0.2.
constexpr double kFixedPriorScale = 1e-3;

struct Row {
  std::string protocol, texture;
  st::Score score;
};

std::string fmt(double v, int digits) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", digits, v);
  return buf;
}

std::string table(const std::vector<Row>& rows, const std::string& protocol) {
  std::ostringstream o;
  o << "| texture | method | depth RMSE (mm) | median abs depth error (mm) | blur RMSE (px) | all-in-focus "
       "RMSE | "
       "all-in-focus RMSE at true depth | image A RMSE (no noise) | time (s) | hypotheses |\n"
    << "|---|---|---|---|---|---|---|---|---|---|\n";
  for (const auto& r : rows) {
    if (r.protocol != protocol) continue;
    const auto& s = r.score;
    o << "| " << r.texture << " | " << st::method_label(s.method) << " | " << fmt(s.depth_rmse_mm, 1) << " | "
      << fmt(s.depth_median_abs_mm, 1) << " | " << fmt(s.blur_rmse_px, 3) << " | " << fmt(s.allfocus_rmse, 4)
      << " | " << (std::isnan(s.oracle_allfocus_rmse) ? std::string("–") : fmt(s.oracle_allfocus_rmse, 4))
      << " | " << fmt(s.input_rmse, 4) << " | " << fmt(s.time_s, 2) << " | "
      << s.report.value("hypotheses_used", 0) << " |\n";
  }
  return o.str();
}

// One line per texture: does the coded pair beat both baselines on depth and on all-in-focus?
std::string verdict(const std::vector<Row>& rows, const std::string& protocol) {
  std::ostringstream o;
  for (const char* tex : {"strong", "weak"}) {
    const st::Score *c = nullptr, *p = nullptr, *t = nullptr;
    for (const auto& r : rows) {
      if (r.protocol != protocol || r.texture != tex) continue;
      if (r.score.method == st::Method::kCodedPair) c = &r.score;
      if (r.score.method == st::Method::kCircularPair) p = &r.score;
      if (r.score.method == st::Method::kTwoFocalPlanes) t = &r.score;
    }
    if (!c || !p || !t) continue;
    auto mark = [](bool ok) { return ok ? "holds" : "**does not hold**"; };
    o << "- " << tex << " texture: lower depth RMSE than the circular pair "
      << mark(c->depth_rmse_mm < p->depth_rmse_mm) << " (" << fmt(c->depth_rmse_mm, 1) << " vs "
      << fmt(p->depth_rmse_mm, 1) << " mm), than two focal planes "
      << mark(c->depth_rmse_mm < t->depth_rmse_mm) << " (vs " << fmt(t->depth_rmse_mm, 1)
      << " mm); lower all-in-focus RMSE than the circular pair " << mark(c->allfocus_rmse < p->allfocus_rmse)
      << " (" << fmt(c->allfocus_rmse, 4) << " vs " << fmt(p->allfocus_rmse, 4) << "), than two focal planes "
      << mark(c->allfocus_rmse < t->allfocus_rmse) << " (vs " << fmt(t->allfocus_rmse, 4) << ").\n";
  }
  return o.str();
}

}  // namespace

int main(int argc, char** argv) {
  st::Setup base;
  base.width = 640;
  base.height = 480;
  std::string markdown, data, only;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&](const char* key) -> const char* {
      const std::size_t n = std::strlen(key);
      return a.compare(0, n, key) == 0 ? argv[i] + n : nullptr;
    };
    if (const char* v = value("--width="))
      base.width = std::atoi(v);
    else if (const char* v2 = value("--height="))
      base.height = std::atoi(v2);
    else if (const char* v3 = value("--seed="))
      base.seed = std::atoi(v3);
    else if (const char* v4 = value("--markdown="))
      markdown = v4;
    else if (const char* v5 = value("--data="))
      data = v5;
    else if (const char* v6 = value("--only="))
      only = v6;
    else if (a == "--register")
      base.register_pair = true;
    else {
      std::cerr << "usage: coded_staircase [--width=N] [--height=N] [--seed=N] [--markdown=FILE] "
                   "[--data=FILE] [--only=VARIANT,...] [--register]\n";
      return 2;
    }
  }
  if (base.width < 64 || base.height < 64) {
    std::cerr << "coded_staircase: frames of at least 64×64 px\n";
    return 2;
  }
  const std::filesystem::path work =
      std::filesystem::temp_directory_path() / ("psfcam-staircase-" + std::to_string(::getpid()));
  std::vector<Row> rows;
  nlohmann::json out = {{"width", base.width},       {"height", base.height}, {"seed", base.seed},
                        {"f_number", base.f_number}, {"sigma", base.sigma},   {"border_px", base.border_px}};
  enum class Prior { kFixed, kMatched, kFitted };
  struct Variant {
    std::string name;
    st::NoiseProtocol noise;
    Prior prior;
  };
  std::vector<Variant> variants{{"thesis", st::NoiseProtocol::kThesis, Prior::kFixed},
                                {"thesis_matched_prior", st::NoiseProtocol::kThesis, Prior::kMatched},
                                {"thesis_fitted_prior", st::NoiseProtocol::kThesis, Prior::kFitted},
                                {"physical", st::NoiseProtocol::kPhysical, Prior::kFixed},
                                {"physical_matched_prior", st::NoiseProtocol::kPhysical, Prior::kMatched},
                                {"physical_fitted_prior", st::NoiseProtocol::kPhysical, Prior::kFitted}};
  if (!only.empty())
    variants.erase(std::remove_if(variants.begin(), variants.end(),
                                  [&](const Variant& v) {
                                    return ("," + only + ",").find("," + v.name + ",") == std::string::npos;
                                  }),
                   variants.end());
  // The first run at each padded size measures its FFT plans (seconds, kept for the process): one
  // untimed run per method first, so the time column is the steady-state cost.
  for (const st::Method m : st::methods()) st::run(m, base, work);
  for (const auto& variant : variants) {
    const std::string& pname = variant.name;
    for (const char* tex : {"strong", "weak"}) {
      // the matched prior is the fixed one for the strong texture: only the weak one is rerun
      if (variant.prior == Prior::kMatched && std::string(tex) == "strong") continue;
      for (const st::Method m : st::methods()) {
        st::Setup s = base;
        s.texture = tex;
        s.noise = variant.noise;
        s.oracle_allfocus = variant.noise == st::NoiseProtocol::kThesis;
        s.prior_scale = variant.prior == Prior::kMatched ? st::matched_prior_scale(tex) : kFixedPriorScale;
        s.fit_prior = variant.prior == Prior::kFitted;
        if (s.fit_prior) s.prior_scale = 0;
        Row r{pname, tex, st::run(m, s, work)};
        std::cerr << pname << " " << tex << " " << st::method_id(m) << ": depth "
                  << fmt(r.score.depth_rmse_mm, 1) << " mm, blur " << fmt(r.score.blur_rmse_px, 3)
                  << " px (±1 px " << fmt(r.score.blur_within_1px, 3) << "), all-in-focus "
                  << fmt(r.score.allfocus_rmse, 4) << " (input " << fmt(r.score.input_rmse, 4) << "), "
                  << fmt(r.score.time_s, 2) << " s\n";
        // one column through every step (the middle row) for the plot
        const int y = s.height / 2;
        std::vector<float> est, truth;
        for (int x = 0; x < s.width; ++x) {
          est.push_back(r.score.depth_m.at<float>(y, x));
          truth.push_back(r.score.truth_depth_m.at<float>(y, x));
        }
        // the depth map every `stride` px, for the figure
        const int stride = std::max(1, s.width / 160);
        std::vector<std::vector<float>> map, truth_map;
        for (int yy = 0; yy < s.height; yy += stride) {
          map.emplace_back(), truth_map.emplace_back();
          for (int x = 0; x < s.width; x += stride) {
            map.back().push_back(r.score.depth_m.at<float>(yy, x));
            truth_map.back().push_back(r.score.truth_depth_m.at<float>(yy, x));
          }
        }
        out["runs"].push_back({{"depth_map_m", map},
                               {"truth_map_m", truth_map},
                               {"stride", stride},
                               {"protocol", pname},
                               {"texture", tex},
                               {"method", st::method_id(m)},
                               {"label", st::method_label(m)},
                               {"depth_rmse_mm", r.score.depth_rmse_mm},
                               {"depth_median_abs_mm", r.score.depth_median_abs_mm},
                               {"blur_rmse_px", r.score.blur_rmse_px},
                               {"allfocus_rmse", r.score.allfocus_rmse},
                               {"input_rmse", r.score.input_rmse},
                               {"oracle_allfocus_rmse", std::isnan(r.score.oracle_allfocus_rmse)
                                                            ? nlohmann::json(nullptr)
                                                            : nlohmann::json(r.score.oracle_allfocus_rmse)},
                               {"prior_scale", r.score.report["prior"]["scale"]},
                               {"prior", r.score.report["prior"]},
                               {"time_s", r.score.time_s},
                               {"pixels", r.score.pixels},
                               {"non_finite", r.score.non_finite},
                               {"blur_range_px", {r.score.blur_lo_px, r.score.blur_hi_px}},
                               {"hypotheses", r.score.report.value("hypotheses_used", 0)},
                               {"row", y},
                               {"depth_row_m", est},
                               {"truth_row_m", truth}});
        rows.push_back(std::move(r));
      }
    }
  }
  std::filesystem::remove_all(work);
  const std::vector<std::pair<std::string, std::string>> titles{
      {"thesis",
       "Thesis protocol (identical Gaussian noise σ = 0.005 on brightness-normalised images), fixed prior "
       "(scale 1e-3)"},
      {"thesis_matched_prior",
       "Thesis protocol, weak texture with the prior matched to its contrast by hand (scale " +
           fmt(st::matched_prior_scale("weak") * 1e5, 0) + "e-5)"},
      {"thesis_fitted_prior", "Thesis protocol, prior fitted to the pair (prior_scale=auto)"},
      {"physical",
       "Physical protocol (simulator's Poisson–Gaussian noise, one exposure for both frames), fixed prior"},
      {"physical_matched_prior", "Physical protocol, weak texture with the matched prior"},
      {"physical_fitted_prior", "Physical protocol, prior fitted to the pair (prior_scale=auto)"}};
  std::ostringstream md;
  for (const auto& [name, title] : titles) {
    if (std::none_of(rows.begin(), rows.end(), [&](const Row& r) { return r.protocol == name; })) continue;
    md << "#### " << title << "\n\n" << table(rows, name) << "\n" << verdict(rows, name) << "\n";
  }
  std::cout << md.str();
  if (!markdown.empty()) std::ofstream(markdown) << md.str();
  if (!data.empty()) std::ofstream(data) << out.dump(1) << "\n";
  return 0;
}
