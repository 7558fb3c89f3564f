// Depth from diffusion speed on the reference workload: a 1280×1024 pair, 30 diffusion sizes in the
// full range (size_range=auto, the default, searches those the pair shows), FFTW float with 2 threads (target
// ≤ 1.0 s wall in Release on the 2-core machine).
#include <benchmark/benchmark.h>

#include <numbers>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/blur_search.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/presets.hpp"

namespace {

using namespace psfcam;

struct Pair {
  cv::Mat clear;
  cv::Mat diffused;
};

const Pair& reference_pair() {
  static const Pair pair = [] {
    Pair p;
    cv::RNG rng(7);
    cv::Mat acc(1024, 1280, CV_32FC1, cv::Scalar(0));
    for (double s : {0.8, 1.6, 3.2, 6.4}) {
      cv::Mat n(acc.size(), CV_32FC1);
      rng.fill(n, cv::RNG::NORMAL, 0.0, 1.0);
      cv::GaussianBlur(n, n, cv::Size(0, 0), s);
      acc += n * s;
    }
    cv::normalize(acc, p.clear, 0.2, 0.8, cv::NORM_MINMAX);
    cv::GaussianBlur(p.clear, p.diffused, cv::Size(0, 0), 5.0);
    p.diffused = p.diffused * 0.9;
    return p;
  }();
  return pair;
}

pipeline::diffusion::DiffusionPairConfig reference_config(int threads) {
  pipeline::diffusion::DiffusionPairConfig c;
  c.diffuser = {optics::DiffuserProfile::kGaussian, 20.0 * std::numbers::pi / 180.0};
  c.camera = {500.0, 55.56, 0.010, 639.5, 511.5};
  c.depth_min_mm = 0.0;
  c.depth_max_mm = 3.0;
  c.hypotheses = 30;
  c.fft_threads = threads;
  return c;
}

// Times the reference pair under `config`, one run per iteration.
void time_reference_pair(benchmark::State& state, const pipeline::diffusion::DiffusionPairConfig& config) {
  const Pair& p = reference_pair();
  for (auto _ : state) {
    auto r = pipeline::diffusion::run_diffusion_pair(p.clear, p.diffused, config);
    benchmark::DoNotOptimize(r.depth_mm.data);
  }
}

void BM_DiffusionPair_1280x1024_30Sizes(benchmark::State& state) {
  const Pair& p = reference_pair();
  const auto config = reference_config(static_cast<int>(state.range(0)));
  double search_s = 0.0;
  double coarse_s = 0.0;
  int searched = 0;
  std::size_t costed = 0;
  for (auto _ : state) {
    auto r = pipeline::diffusion::run_diffusion_pair(p.clear, p.diffused, config);
    search_s = r.report["stages"][1]["ms"].get<double>() / 1e3;
    searched = r.report["search"]["sizes_px"]["count"].get<int>();
    costed = r.report["search"]["sizes_px"]["outside_costed"].size();
    const auto& m = r.report["search"]["size_range"]["measured"];
    coarse_s = m.contains("coarse") ? m["coarse"]["ms"].get<double>() / 1e3 : 0.0;
    benchmark::DoNotOptimize(r.depth_mm.data);
  }
  state.counters["search_s"] = search_s;
  state.counters["coarse_s"] = coarse_s;  // part of search_s
  state.counters["outside_costed"] = static_cast<double>(costed);
  state.counters["Mpx"] = 1280.0 * 1024.0 / 1e6;
  state.counters["sizes"] = 30;
  state.counters["searched"] = searched;
}
BENCHMARK(BM_DiffusionPair_1280x1024_30Sizes)
    ->Arg(1)
    ->Arg(2)
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime()
    ->Iterations(3);

// The reference pair is one diffusion size (a 5 px Gaussian) of the 0..12.4 px the 0..3 mm range
// allows: size_range=auto searches a few sizes about it; `full` all 30, as before size_range.
void BM_DiffusionPair_1280x1024_30Sizes_FullRange(benchmark::State& state) {
  auto config = reference_config(2);
  config.size_range = "full";
  time_reference_pair(state, config);
}
BENCHMARK(BM_DiffusionPair_1280x1024_30Sizes_FullRange)
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime()
    ->Iterations(3);

// work_scale=2 (the search on the pair reduced 2×) with the 30 sizes of the defaults, and the fast
// preset as presets.cpp defines it.
void BM_DiffusionPair_1280x1024_30Sizes_HalfSize(benchmark::State& state) {
  auto config = reference_config(2);
  config.work_scale = 2;
  time_reference_pair(state, config);
}
BENCHMARK(BM_DiffusionPair_1280x1024_30Sizes_HalfSize)
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime()
    ->Iterations(3);

void BM_DiffusionPair_1280x1024_FastPreset(benchmark::State& state) {
  auto config = reference_config(2);
  // the preset's own keys (presets.cpp), so the case follows the preset if it changes
  const nlohmann::json fast = pipeline::apply_preset("diffusion_pair", {{"preset", "fast"}});
  config.work_scale = fast.value("work_scale", config.work_scale);
  config.hypotheses = fast.value("hypotheses", config.hypotheses);
  config.window_radius_px = fast.value("window_radius_px", config.window_radius_px);
  config.size_range = fast.value("size_range", config.size_range);
  time_reference_pair(state, config);
}
BENCHMARK(BM_DiffusionPair_1280x1024_FastPreset)->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(3);

// A scene spanning the range: eight bands diffused by 1..12 px. size_range=auto's coarse pass
// finds (nearly) the whole range and searches all of it; the difference from `full` is its cost.
const Pair& wide_pair() {
  static const Pair pair = [] {
    Pair p;
    p.clear = reference_pair().clear;
    p.diffused = p.clear.clone();
    const int bands = 8;
    for (int i = 0; i < bands; ++i) {
      const double sigma = 1.0 + 11.0 * i / (bands - 1);
      cv::Mat d;
      cv::GaussianBlur(p.clear, d, cv::Size(0, 0), sigma);
      const cv::Rect band(i * p.clear.cols / bands, 0, p.clear.cols / bands, p.clear.rows);
      d(band).copyTo(p.diffused(band));
    }
    p.diffused = p.diffused * 0.9;
    return p;
  }();
  return pair;
}

void BM_DiffusionPair_1280x1024_WideScene(benchmark::State& state) {
  const Pair& p = wide_pair();
  auto config = reference_config(2);
  config.size_range = state.range(0) ? "auto" : "full";
  int searched = 0;
  for (auto _ : state) {
    auto r = pipeline::diffusion::run_diffusion_pair(p.clear, p.diffused, config);
    searched = r.report["search"]["sizes_px"]["count"].get<int>();
    benchmark::DoNotOptimize(r.depth_mm.data);
  }
  state.counters["sizes"] = searched;
}
BENCHMARK(BM_DiffusionPair_1280x1024_WideScene)
    ->Arg(1)
    ->Arg(0)
    ->ArgName("auto")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime()
    ->Iterations(3);

void BM_DiffusionPair_PillboxSizes(benchmark::State& state) {
  auto config = reference_config(2);
  config.diffuser.profile = optics::DiffuserProfile::kPillbox;
  time_reference_pair(state, config);
}
BENCHMARK(BM_DiffusionPair_PillboxSizes)->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(3);

}  // namespace

BENCHMARK_MAIN();
