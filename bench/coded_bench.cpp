// Coded-aperture speed figures (issue 5 targets, Release build, this 2-core machine):
//   GA with Table 3.1 settings (320 000 evaluations target ≤ 20 s), coded-pair depth 1280×1024 with
//   30 blur sizes (≤ 1.0 s), deblurring at 20 depths 1280×1024 (≤ 0.5 s).
// `coded_bench --chart-data=DIR` instead dumps the raw criteria data (R vs σ, spectrum slices,
// M curves, GA vs randomised linear search) as one JSON file; the charts in docs/results/coded
// are drawn by bench/coded_charts.py from the psfcam CLI, not from this file.
#include <benchmark/benchmark.h>

#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/aperture_search.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"
#include "psfcam/pipeline/coded/deconvolution.hpp"
#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "synthetic_images.hpp"

using namespace psfcam::pipeline::coded;
namespace optics = psfcam::optics;

namespace {

cv::Mat texture(int rows, int cols, int seed) { return psfcam::testing::octave_texture(rows, cols, seed); }

cv::Mat blur(const cv::Mat& sharp, const cv::Mat& psf) { return psfcam::testing::convolve(sharp, psf); }

void BM_ApertureCriterionEvaluation(benchmark::State& state) {
  ApertureCriterion crit(CriterionSettings{});
  const cv::Mat t = optics::levin2007_transmittance();
  for (auto _ : state) benchmark::DoNotOptimize(crit.deblur_error(t));
  state.counters["us_per_eval"] =
      benchmark::Counter(1e6, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_ApertureCriterionEvaluation);

void BM_GeneticSearchTable31(benchmark::State& state) {
  GeneticSettings ga;  // Table 3.1: 13×13, S 4000, M 400, c1 0.2, c2 0.05, G 80, 2 threads
  for (auto _ : state) {
    const SingleSearchResult r = genetic_search_single(CriterionSettings{}, ga);
    state.counters["evaluations"] = static_cast<double>(r.evaluations);
    state.counters["seconds"] = r.seconds;
    state.counters["s_per_320k_evals"] = r.seconds * 320000.0 / r.evaluations;
    state.counters["R"] = r.best_score;
  }
}
BENCHMARK(BM_GeneticSearchTable31)->Iterations(1)->Unit(benchmark::kSecond)->UseRealTime();

void BM_CodedPairDepth1280x1024(benchmark::State& state) {
  const cv::Mat sharp = texture(1024, 1280, 1);
  const cv::Mat ta = optics::levin2007_transmittance();
  cv::Mat tb;
  cv::flip(ta, tb, 1);
  const cv::Mat ia = blur(sharp, pattern_psf(ta, 8.0)), ib = blur(sharp, pattern_psf(tb, 8.0));
  PairDfdSettings s;
  s.value_min = 0.5;
  s.value_max = 15.0;
  s.coarse_step = 0.5;  // exactly 30 blur sizes, no fine pass
  s.fine_step = 0.5;
  s.register_pair = state.range(0) == 1;
  s.auto_step = state.range(0) == 2;  // the spacing the pair resolves (here 0.5 px: 30 sizes too)
  // The first call in a process also measures FFT plans for this size (FFTW wisdom, kept for the
  // process — the daemon pays it once); it is reported apart and not timed with the rest.
  const auto c0 = std::chrono::steady_clock::now();
  pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
  state.counters["first_call_s"] =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - c0).count();
  for (auto _ : state) {
    const PairDfdResult r = pair_dfd(ia, ib, ta, tb, same_focus_blur_map(), s);
    const auto& t = r.report["timing"];
    state.counters["hypotheses"] = static_cast<double>(r.hypotheses.size());
    state.counters["register_s"] = t["register_s"].get<double>();
    state.counters["setup_s"] = t.value("setup_s", 0.0);
    state.counters["hypotheses_s"] = t["hypotheses_s"].get<double>();
    state.counters["refine_s"] = t["refine_s"].get<double>();
    state.counters["allfocus_s"] = t.value("allfocus_s", 0.0);
    state.counters["spacing_s"] = t.value("spacing_s", 0.0);
  }
}
// Arg 0: the pair taken as registered; 1: registered; 2: as 0 with coarse_step_px "auto".
BENCHMARK(BM_CodedPairDepth1280x1024)
    ->Arg(0)
    ->Arg(1)
    ->Arg(2)
    ->Iterations(2)
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

void BM_Deblur20Depths1280x1024(benchmark::State& state) {
  const cv::Mat sharp = texture(1024, 1280, 2);
  const cv::Mat t = optics::levin2007_transmittance();
  const cv::Mat img = blur(sharp, pattern_psf(t, 10.0));
  DeblurSettings s;
  {
    // the first Deblurrer of a size in a process measures its FFT plans (reported, not timed)
    const auto c0 = std::chrono::steady_clock::now();
    Deblurrer first(img, 24, s);
    state.counters["first_plan_s"] =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - c0).count();
  }
  for (auto _ : state) {
    Deblurrer d(img, 24, s);  // one image spectrum, reused by every depth
    for (int i = 0; i < 20; ++i) benchmark::DoNotOptimize(d.deblur(pattern_psf(t, 1.0 + i)).data);
  }
}
BENCHMARK(BM_Deblur20Depths1280x1024)->Iterations(3)->Unit(benchmark::kMillisecond)->UseRealTime();

// ------------------------------------------------------------------------ chart data

nlohmann::json chart_data(const std::filesystem::path& bank) {
  nlohmann::json out;
  const std::vector<double> sigmas{0.0001, 0.001, 0.002, 0.005, 0.008, 0.01, 0.02, 0.03};
  std::map<std::string, cv::Mat> refs{{"circular", optics::circular_transmittance(33)},
                                      {"levin2007", optics::levin2007_transmittance()},
                                      {"veeraraghavan2007", optics::veeraraghavan2007_transmittance()}};
  // R vs σ (fig 3.2 bottom / table): references and each bank pattern at every σ
  nlohmann::json rvs = {{"sigma", sigmas}};
  std::map<std::string, cv::Mat> bank_patterns;
  for (double s : sigmas) {
    std::ostringstream name;
    name << "sigma-" << s;
    const auto p = bank / (name.str() + ".json");
    if (std::filesystem::exists(p))
      bank_patterns["opt " + name.str()] = optics::load_aperture(p).transmittance;
  }
  auto all = refs;
  all.insert(bank_patterns.begin(), bank_patterns.end());
  for (const auto& [id, t] : all) {
    std::vector<double> r;
    for (double s : sigmas) {
      CriterionSettings c;
      c.sigma = s;
      r.push_back(ApertureCriterion(c).deblur_error(t));
    }
    rvs["R"][id] = r;
  }
  out["r_vs_sigma"] = rvs;
  // power-spectrum slices (fig 3.3)
  CriterionSettings c;
  ApertureCriterion crit(c);
  for (const auto& [id, t] : all) out["spectrum_slices"][id] = crit.power_spectrum_slice(t);
  // M curves of circular pairs at d* = 33, 15, 7 (fig 4.4) and ratio sweep (fig 4.5)
  for (double d : {33.0, 15.0, 7.0}) {
    PairSettings ps;
    ps.blur_px = d;
    ps.grid = 128;
    PairCriterion pc(ps);
    const PairCurve curve =
        pc.curve(optics::circular_transmittance(65), optics::circular_transmittance(65, 1 / 1.5));
    out["m_curves"][std::to_string(static_cast<int>(d))] = {{"c", curve.c}, {"M", curve.m}};
  }
  for (const char* model : {"same_sigma", "shot"}) {
    PairSettings ps;
    ps.grid = 128;
    ps.noise = noise_model_from_string(model);
    PairCriterion pc(ps);
    std::vector<double> ratios, scores;
    for (double r = 1.1; r <= 3.0 + 1e-9; r += 0.1) {
      ratios.push_back(r);
      scores.push_back(
          pc.score(optics::circular_transmittance(65), optics::circular_transmittance(65, 1 / r)));
    }
    out["ratio_sweep"][model] = {{"ratio", ratios}, {"R", scores}};
  }
  {
    PairSettings ps;
    ps.grid = 128;
    ps.noise = NoiseModel::kRead;
    PairCriterion pc(ps);
    std::vector<double> ratios, scores;
    for (double r = 1.1; r <= 3.0 + 1e-9; r += 0.1) {
      ratios.push_back(r);
      scores.push_back(pc.gaussian_curve(15.0 / 4, r, 1.0, 1.0 / (r * r)).score);
    }
    out["ratio_sweep"]["gaussian_read"] = {{"ratio", ratios}, {"R", scores}};
  }
  // fig 4.8: M curve of the optimised pair (if in the bank) vs the circular pair
  if (std::filesystem::exists(bank / "pair-A.json")) {
    PairSettings ps;
    PairCriterion pc(ps);
    const PairCurve opt = pc.curve(optics::load_aperture(bank / "pair-A.json").transmittance,
                                   optics::load_aperture(bank / "pair-B.json").transmittance);
    const PairCurve circ =
        pc.curve(optics::circular_transmittance(33), optics::circular_transmittance(33, 1 / 1.5));
    out["pair_m_curves"] = {{"c", opt.c}, {"optimised", opt.m}, {"circular_1_5", circ.m}};
  }
  // GA vs randomised linear search (fig 3.2), σ = 0.005, Table 3.1 budget
  GeneticSettings ga;
  CriterionSettings c5;
  const SingleSearchResult g = genetic_search_single(c5, ga);
  const SingleSearchResult r = random_linear_search_single(c5, ga);
  out["convergence"] = {
      {"ga", {{"evaluations", g.evaluations_per_generation}, {"R", g.best_per_generation}}},
      {"random", {{"evaluations", r.evaluations_per_generation}, {"R", r.best_per_generation}}}};
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    if (std::strncmp(argv[i], "--chart-data=", 13) == 0) {
      const std::filesystem::path dir(argv[i] + 13);
      std::filesystem::create_directories(dir);
      const auto data = chart_data(std::filesystem::path(PSFCAM_SOURCE_DIR) / "config/apertures");
      std::ofstream(dir / "coded_chart_data.json") << data.dump(1) << "\n";
      std::cout << "wrote " << (dir / "coded_chart_data.json").string() << "\n";
      return 0;
    }
  }
  benchmark::Initialize(&argc, argv);
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
