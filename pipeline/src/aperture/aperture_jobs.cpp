#include "psfcam/pipeline/coded/aperture_jobs.hpp"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/aperture_search.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"
#include "psfcam/pipeline/param_table.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {
namespace {

using coded::CriterionSettings;
using coded::NoiseModel;
using coded::PairSettings;

// The shared reader (param_table.hpp): numbers or numeric text, booleans true/false or the same text.
template <class T>
T get_number(const nlohmann::json& p, const std::string& key, T fallback, double lo, double hi) {
  if (!p.contains(key) || p[key].is_null()) return fallback;
  const std::string field = "params." + key;
  const double v = read_number(field, p[key]);
  if (!between(lo, hi).contains(v)) detail::out_of_range(key, between(lo, hi).text(), p[key]);
  if (std::is_integral_v<T> && std::floor(v) != v)
    throw PipelineError(field, field + " must be an integer, got " + p[key].dump());
  return static_cast<T>(v);
}

bool get_bool(const nlohmann::json& p, const std::string& key, bool fallback) {
  if (!p.contains(key) || p[key].is_null()) return fallback;
  return read_bool("params." + key, p[key]);
}

NoiseModel get_noise(const nlohmann::json& p, NoiseModel fallback) {
  if (!p.contains("noise_model") || p["noise_model"].is_null()) return fallback;
  if (!p["noise_model"].is_string()) throw PipelineError("params.noise_model", "expected a string");
  try {
    return coded::noise_model_from_string(p["noise_model"].get<std::string>());
  } catch (const std::invalid_argument& e) {
    throw PipelineError("params.noise_model", e.what());
  }
}

void check_object(const nlohmann::json& p) {
  if (!p.is_object()) throw PipelineError("params", "expected a JSON object");
}

CriterionSettings single_settings(const nlohmann::json& p) {
  CriterionSettings s;
  s.sigma = get_number<double>(p, "sigma", s.sigma, 1e-6, 1.0);
  s.blur_px = get_number<double>(p, "blur_px", s.blur_px, 0.0, 200.0);
  s.grid = get_number<int>(p, "grid", s.grid, 8, 1024);
  if (s.grid < 2 * s.blur_px + 4)
    throw PipelineError("params.grid", "expected a grid at least twice the blur size plus 4");
  s.prior.alpha = get_number<double>(p, "prior_alpha", s.prior.alpha, 0.5, 4.0);
  s.noise = get_noise(p, s.noise);
  if (get_bool(p, "lcos", false)) s.light = coded::lcos_light_model();
  return s;
}

PairSettings pair_settings(const nlohmann::json& p) {
  PairSettings s;
  s.sigma = get_number<double>(p, "sigma", s.sigma, 1e-6, 1.0);
  s.blur_px = get_number<double>(p, "pair_blur_px", get_number<double>(p, "blur_px", s.blur_px, 0.0, 200.0),
                                 0.0, 200.0);
  s.grid = get_number<int>(p, "grid", s.grid, 8, 1024);
  if (s.grid < 3 * s.blur_px)
    throw PipelineError("params.grid", "expected a grid at least 3 × the pair blur size");
  s.prior.alpha = get_number<double>(p, "prior_alpha", s.prior.alpha, 0.5, 4.0);
  s.noise = get_noise(p, s.noise);
  if (get_bool(p, "lcos", false)) s.light = coded::lcos_light_model();
  return s;
}

nlohmann::json pattern_json(const cv::Mat& t) {
  nlohmann::json rows = nlohmann::json::array();
  for (int y = 0; y < t.rows; ++y) {
    nlohmann::json row = nlohmann::json::array();
    for (int x = 0; x < t.cols; ++x) row.push_back(std::round(t.at<float>(y, x) * 1e4) / 1e4);
    rows.push_back(row);
  }
  return rows;
}

optics::AperturePattern load_named(const std::string& spec, const std::string& field) {
  try {
    return optics::named_aperture(spec);
  } catch (const optics::ApertureError& e) {
    throw PipelineError(field, e.what());
  }
}

}  // namespace

nlohmann::json evaluate_apertures(const nlohmann::json& params) {
  check_object(params);
  if (!params.contains("patterns") || !params["patterns"].is_array() || params["patterns"].empty())
    throw PipelineError("params.patterns", "expected a non-empty list of pattern names or files");
  std::vector<optics::AperturePattern> patterns;
  for (std::size_t i = 0; i < params["patterns"].size(); ++i) {
    const auto& v = params["patterns"][i];
    const std::string field = "params.patterns[" + std::to_string(i) + "]";
    if (!v.is_string()) throw PipelineError(field, "expected a pattern name or file path");
    patterns.push_back(load_named(v.get<std::string>(), field));
  }
  return evaluate_apertures(params, patterns);
}

nlohmann::json evaluate_apertures(const nlohmann::json& params,
                                  const std::vector<optics::AperturePattern>& patterns) {
  check_object(params);
  if (patterns.empty()) throw PipelineError("params.patterns", "expected a non-empty list of patterns");
  const CriterionSettings s = single_settings(params);
  const bool slices = get_bool(params, "slices", false);
  coded::ApertureCriterion crit(s);
  nlohmann::json results = nlohmann::json::array();
  for (const auto& p : patterns) {
    const double r = crit.deblur_error(p.transmittance);
    const cv::Mat eff = coded::effective_transmittance(p.transmittance, s.light);
    nlohmann::json item = {{"id", p.id},
                           {"description", p.description},
                           {"size", p.transmittance.rows},
                           {"R", r},
                           {"rmse", std::sqrt(r)},
                           {"open_fraction", optics::open_fraction(p.transmittance)},
                           {"light_fraction", cv::mean(eff)[0]},
                           {"sigma_effective", coded::effective_sigma(s.sigma, cv::mean(eff)[0], s.noise)}};
    if (slices) item["power_spectrum_slice"] = crit.power_spectrum_slice(p.transmittance);
    results.push_back(item);
  }
  nlohmann::json out = {{"criterion", s.to_json()}, {"results", results}};
  if (get_bool(params, "pair", false)) {
    if (patterns.size() != 2)
      throw PipelineError("params.patterns", "pair evaluation expects exactly two patterns");
    const PairSettings ps = pair_settings(params);
    coded::PairCriterion pc(ps);
    const coded::PairCurve c = pc.curve(patterns[0].transmittance, patterns[1].transmittance);
    out["pair"] = {{"criterion", ps.to_json()}, {"R", c.score},      {"c", c.c}, {"M", c.m},
                   {"sigma1", c.sigma1},        {"sigma2", c.sigma2}};
  }
  return out;
}

namespace {

using SearchReport = std::function<void(double, const coded::SearchProgress&)>;

// The genetic search's settings (Table 3.1, or the pair search's), from the request.
coded::GeneticSettings genetic_settings(const nlohmann::json& params, bool pair) {
  coded::GeneticSettings ga;
  if (pair) ga = coded::PairSearchSettings{}.ga;
  ga.grid_n = get_number<int>(params, "grid_n", ga.grid_n, 3, 33);
  ga.population = get_number<int>(params, "population", ga.population, 4, 200000);
  ga.keep = get_number<int>(params, "keep", ga.keep, 2, 200000);
  if (ga.keep > ga.population) throw PipelineError("params.keep", "expected keep <= population");
  ga.crossover = get_number<double>(params, "crossover", ga.crossover, 0.0, 1.0);
  ga.mutation = get_number<double>(params, "mutation", ga.mutation, 0.0, 1.0);
  ga.generations = get_number<int>(params, "generations", ga.generations, 1, 100000);
  ga.threads = get_number<int>(params, "threads", ga.threads, 1, 64);
  ga.seed = get_number<std::uint64_t>(params, "seed", ga.seed, 0, 1e15);
  return ga;
}

// One aperture for deblurring (eq 3.15), by the genetic search or a baseline; saved to out_path.
nlohmann::json optimize_single(const nlohmann::json& params, const coded::GeneticSettings& ga,
                               const std::string& method, int patience, const std::string& out_path,
                               const std::string& sigma_tag, const SearchReport& report,
                               const std::atomic<bool>* cancel) {
  nlohmann::json out;
  const CriterionSettings s = single_settings(params);
  // random_linear (the fig 3.2 baseline) and random (independent random patterns) spend the
  // genetic search's evaluation budget and report their best so far at the same evaluation
  // counts ("curve", "curve_evaluations").
  const coded::SingleSearchResult r =
      method == "genetic"         ? coded::genetic_search_single(s, ga, report, cancel)
      : method == "random_linear" ? coded::random_linear_search_single(s, ga, patience, report, cancel)
                                  : coded::random_sampling_search_single(s, ga, report, cancel);
  coded::ApertureCriterion crit(s);
  const double r_circ = crit.deblur_error(optics::circular_transmittance(33));
  const char* method_name = method == "genetic"         ? "genetic (Table 3.1)"
                            : method == "random_linear" ? "randomised linear (fig 3.2)"
                                                        : "random patterns";
  nlohmann::json search = {{"method", method_name},         {"grid_n", ga.grid_n},
                           {"population", ga.population},   {"keep", ga.keep},
                           {"generations", ga.generations}, {"seed", ga.seed}};
  if (method == "genetic") {
    search["crossover"] = ga.crossover;
    search["mutation"] = ga.mutation;
    search["threads"] = ga.threads;
  } else {
    if (method == "random_linear") search["patience"] = patience;
    search["threads"] = 1;
  }
  out = {{"kind", "single"},
         {"criterion", s.to_json()},
         {"search", search},
         {"R", r.best_score},
         {"R_circular", r_circ},
         {"curve", r.best_per_generation},
         {"curve_evaluations", r.evaluations_per_generation},
         {"evaluations", r.evaluations},
         {"seconds", r.seconds},
         {"cancelled", cancel && cancel->load()},
         {"open_fraction", optics::open_fraction(r.best)},
         {"pattern", pattern_json(r.best)}};
  if (!out_path.empty()) {
    // "sigma-0.005" has no extension to replace: only a given .json/.png is stripped
    std::filesystem::path base(out_path);
    if (base.extension() == ".json" || base.extension() == ".png") base.replace_extension();
    const std::filesystem::path json_path = base.string() + ".json", png_path = base.string() + ".png";
    optics::AperturePattern ap{base.filename().string(), r.best,
                               std::string(method_name) + " search for sigma " + sigma_tag};
    nlohmann::json extra = out;
    extra.erase("pattern");
    try {
      optics::save_aperture_json(json_path, ap, extra.dump());
      optics::save_aperture_png(png_path, ap, 16);
    } catch (const std::exception& e) {
      throw PipelineError("params.out", e.what());
    }
    out["files"] = {json_path.string(), png_path.string()};
  }
  return out;
}

// A coded pair for DFD (eq 4.8–4.9): genetic on binary pairs, then projected gradient ascent.
nlohmann::json optimize_pair_patterns(const nlohmann::json& params, const coded::GeneticSettings& ga,
                                      const std::string& out_path, const SearchReport& report,
                                      const std::atomic<bool>* cancel) {
  nlohmann::json out;
  coded::PairSearchSettings search;
  search.ga = ga;
  if (params.contains("refine_grids")) {
    if (!params["refine_grids"].is_array())
      throw PipelineError("params.refine_grids", "expected a list of grid sizes");
    search.refine_grids.clear();
    for (const auto& g : params["refine_grids"]) {
      if (!g.is_number_integer() || g.get<int>() < ga.grid_n || g.get<int>() > 65)
        throw PipelineError("params.refine_grids", "expected integers between grid_n and 65");
      search.refine_grids.push_back(g.get<int>());
    }
  }
  search.refine_iterations =
      get_number<int>(params, "refine_iterations", search.refine_iterations, 0, 100000);
  const PairSettings ps = pair_settings(params);
  const coded::PairSearchResult r = coded::optimize_pair(ps, search, report, cancel);
  coded::PairCriterion pc(ps);
  const cv::Mat large = optics::circular_transmittance(33);
  const double r_circ = pc.score(large, optics::circular_transmittance(33, 1.0 / 1.5));
  out = {{"kind", "pair"},
         {"criterion", ps.to_json()},
         {"search",
          {{"method", "genetic on binary pairs, then projected gradient ascent"},
           {"gradient", r.gradient},
           {"grid_n", ga.grid_n},
           {"population", ga.population},
           {"keep", ga.keep},
           {"generations", ga.generations},
           {"seed", ga.seed},
           {"refine_grids", search.refine_grids},
           {"refine_iterations", search.refine_iterations}}},
         {"R", r.best_score},
         {"R_binary", r.binary_score},
         {"R_circular_pair_1_5", r_circ},
         {"curve", r.best_per_generation},
         {"refine_curve", r.refine_scores},
         {"evaluations", r.evaluations},
         {"seconds", r.seconds},
         {"cancelled", cancel && cancel->load()},
         {"pattern_a", pattern_json(r.best1)},
         {"pattern_b", pattern_json(r.best2)}};
  if (!out_path.empty()) {
    std::filesystem::path base(out_path);
    if (base.extension() == ".json" || base.extension() == ".png") base.replace_extension();
    nlohmann::json files = nlohmann::json::array();
    nlohmann::json extra = out;
    extra.erase("pattern_a");
    extra.erase("pattern_b");
    for (int i = 0; i < 2; ++i) {
      const std::filesystem::path p = base.string() + (i == 0 ? "-A" : "-B");
      optics::AperturePattern ap{p.filename().string(), i == 0 ? r.best1 : r.best2,
                                 std::string("coded pair, aperture ") + (i == 0 ? "A" : "B")};
      try {
        optics::save_aperture_json(p.string() + ".json", ap, extra.dump());
        optics::save_aperture_png(p.string() + ".png", ap, 8);
      } catch (const std::exception& e) {
        throw PipelineError("params.out", e.what());
      }
      files.push_back(p.string() + ".json");
      files.push_back(p.string() + ".png");
    }
    out["files"] = files;
  }
  return out;
}

}  // namespace

nlohmann::json optimize_aperture(const nlohmann::json& params,
                                 std::function<void(double, const nlohmann::json&)> progress,
                                 const std::atomic<bool>* cancel) {
  check_object(params);
  const bool pair = get_bool(params, "pair", false);
  const coded::GeneticSettings ga = genetic_settings(params, pair);
  std::string out_path;
  if (params.contains("out") && !params["out"].is_null()) {
    if (!params["out"].is_string()) throw PipelineError("params.out", "expected a file path");
    out_path = params["out"].get<std::string>();
  }
  const SearchReport report = [&](double f, const coded::SearchProgress& p) {
    if (progress)
      progress(f, {{"generation", p.generation}, {"evaluations", p.evaluations}, {"best", p.best_score}});
  };
  const std::string sigma_tag = std::to_string(get_number<double>(params, "sigma", 0.005, 1e-6, 1.0));
  std::string method = "genetic";
  if (params.contains("search") && !params["search"].is_null()) {
    if (!params["search"].is_string() ||
        (params["search"] != "genetic" && params["search"] != "random_linear" &&
         params["search"] != "random"))
      throw PipelineError("params.search", "expected genetic, random_linear or random");
    method = params["search"].get<std::string>();
  }
  if (pair && method != "genetic")
    throw PipelineError("params.search", "pairs are searched by the genetic algorithm only");
  const int patience = get_number<int>(params, "patience", 400, 1, 1000000);
  if (!pair) return optimize_single(params, ga, method, patience, out_path, sigma_tag, report, cancel);
  return optimize_pair_patterns(params, ga, out_path, report, cancel);
}

std::filesystem::path select_bank_pattern(double sigma, const std::filesystem::path& bank_dir) {
  if (!(sigma > 0)) throw PipelineError("sigma", "expected a noise level > 0");
  const auto index_path = bank_dir / "index.json";
  std::ifstream in(index_path);
  if (!in) throw PipelineError("bank_dir", "no aperture bank index at " + index_path.string());
  nlohmann::json index;
  try {
    in >> index;
  } catch (const std::exception& e) {
    throw PipelineError("bank_dir", index_path.string() + " is not valid JSON: " + e.what());
  }
  if (!index.contains("patterns") || !index["patterns"].is_array() || index["patterns"].empty())
    throw PipelineError("bank_dir", index_path.string() + " lists no patterns");
  double best = std::numeric_limits<double>::infinity();
  std::filesystem::path chosen;
  for (const auto& e : index["patterns"]) {
    if (!e.contains("sigma") || !e["sigma"].is_number() || !e.contains("file") || !e["file"].is_string())
      throw PipelineError("bank_dir", index_path.string() + ": each pattern needs sigma and file");
    const double d = std::abs(std::log(e["sigma"].get<double>()) - std::log(sigma));
    if (d < best) best = d, chosen = bank_dir / e["file"].get<std::string>();
  }
  return chosen;
}

double sigma_from_gain(const nlohmann::json& table, double gain_db) {
  const std::string field = "sensor.noise_calibration";
  if (!table.is_array() || table.empty())
    throw PipelineError(field, "expected a non-empty list of {gain_db, sigma}");
  std::vector<std::pair<double, double>> pts;
  for (std::size_t i = 0; i < table.size(); ++i) {
    const auto& e = table[i];
    if (!e.is_object() || !e.contains("gain_db") || !e.contains("sigma") || !e["gain_db"].is_number() ||
        !e["sigma"].is_number() || !(e["sigma"].get<double>() > 0))
      throw PipelineError(field + "[" + std::to_string(i) + "]", "expected {gain_db: number, sigma: > 0}");
    pts.emplace_back(e["gain_db"].get<double>(), e["sigma"].get<double>());
  }
  std::sort(pts.begin(), pts.end());
  if (gain_db <= pts.front().first) return pts.front().second;
  if (gain_db >= pts.back().first) return pts.back().second;
  for (std::size_t i = 1; i < pts.size(); ++i) {
    if (gain_db <= pts[i].first) {
      const auto [g0, s0] = pts[i - 1];
      const auto [g1, s1] = pts[i];
      if (g1 == g0) return s1;
      const double f = (gain_db - g0) / (g1 - g0);
      return std::exp(std::log(s0) + f * (std::log(s1) - std::log(s0)));  // log σ linear in dB
    }
  }
  return pts.back().second;
}

}  // namespace psfcam::pipeline
