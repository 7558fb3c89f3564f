// Focal-sweep pipeline on the reference workload (20 frames, 1280×1024, 12 bits in 16): per-stage
// time, the end-to-end time of stabilise + in-focus image + final index map + depth, peak memory,
// streaming throughput, and accuracy of both methods on a synthetic stack with ground truth.
//
//   sweep_bench                       Google Benchmark timings (+ counters) and a summary table
//   sweep_bench --charts OUT.json [NAME]  speed/accuracy points for bench/sweep_charts.py (only the
//                                         configurations whose name contains NAME, if given)
#include <benchmark/benchmark.h>
#include <malloc.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <string>

#include "psfcam/pipeline/allocator.hpp"
#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"
#include "psfcam/pipeline/sweep/streaming.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"
#include "sweep_scene_score.hpp"
#include "synthetic_images.hpp"

namespace sw = psfcam::pipeline::sweep;

namespace {

constexpr int kFrames = 20;
const cv::Size kSize(1280, 1024);
constexpr int kBits = 12;

struct Workload {
  cv::Mat sharp;                  // CV_32F ground truth texture (reference frame coordinates)
  cv::Mat true_index;             // CV_32F
  std::vector<cv::Mat> frames16;  // CV_16U, 12-bit data
  std::vector<double> focus_distance_m;
};

cv::Mat texture(cv::Size size, std::uint64_t seed) { return psfcam::testing::one_over_f_texture(size, seed); }

// Staircase of 5 bands (indices 2…17) plus a card at index 6 over the middle bands; textured
// everywhere except a flat panel; a hand-shake translation of up to ±2 px per frame.
const Workload& workload() {
  static const Workload w = [] {
    Workload w;
    w.sharp = texture(kSize, 7);
    w.sharp(cv::Rect(1000, 700, 200, 200)).setTo(0.5);  // textureless panel
    w.true_index = cv::Mat(kSize, CV_32F);
    for (int x = 0; x < kSize.width; ++x)
      w.true_index.col(x).setTo(2.0f + 15.0f * std::min(4, x * 5 / kSize.width) / 4.0f);
    w.true_index(cv::Rect(400, 300, 420, 380)).setTo(6.0f);
    std::map<float, cv::Mat> regions;
    for (int y = 0; y < kSize.height; ++y)
      for (int x = 0; x < kSize.width; ++x) {
        const float v = w.true_index.at<float>(y, x);
        auto& m = regions[v];
        if (m.empty()) m = cv::Mat(kSize, CV_8U, cv::Scalar(0));
        m.at<unsigned char>(y, x) = 255;
      }
    cv::RNG rng(3);
    for (int i = 0; i < kFrames; ++i) {
      cv::Mat frame(kSize, CV_32F, cv::Scalar(0));
      for (const auto& [t, mask] : regions) {
        const double sigma = 0.7 * std::abs(i - t);
        cv::Mat b;
        if (sigma < 0.05)
          b = w.sharp;
        else
          cv::GaussianBlur(w.sharp, b, cv::Size(), sigma, 0, cv::BORDER_REFLECT);
        b.copyTo(frame, mask);
      }
      const double dx = 2.0 * std::sin(i * 1.7), dy = 2.0 * std::cos(i * 1.1);
      cv::Mat shifted;
      cv::warpAffine(frame, shifted, cv::Matx23d(1, 0, dx, 0, 1, dy), kSize, cv::INTER_CUBIC,
                     cv::BORDER_REFLECT);
      cv::Mat noise(kSize, CV_32F);
      rng.fill(noise, cv::RNG::NORMAL, 0.0, 0.002);
      shifted += noise;
      cv::Mat q;
      shifted.convertTo(q, CV_16U, (1 << kBits) - 1.0);
      w.frames16.push_back(q);
      w.focus_distance_m.push_back(1.0 / (2.5 - 0.125 * i));
    }
    // The stabiliser aligns to the middle frame: put the truth in its coordinates.
    const int ref = kFrames / 2;
    const cv::Matx23d to_ref(1, 0, 2.0 * std::sin(ref * 1.7), 0, 1, 2.0 * std::cos(ref * 1.1));
    cv::warpAffine(w.sharp, w.sharp, to_ref, kSize, cv::INTER_CUBIC, cv::BORDER_REFLECT);
    cv::warpAffine(w.true_index, w.true_index, to_ref, kSize, cv::INTER_NEAREST, cv::BORDER_REPLICATE);
    malloc_trim(0);
    return w;
  }();
  return w;
}

std::vector<cv::Mat> unit_frames() {
  std::vector<cv::Mat> f(kFrames);
  for (int i = 0; i < kFrames; ++i)
    workload().frames16[static_cast<std::size_t>(i)].convertTo(f[static_cast<std::size_t>(i)], CV_32F,
                                                               1.0 / ((1 << kBits) - 1));
  return f;
}

// Peak resident memory since the last reset (Linux: VmHWM; "5" to clear_refs resets it).
void reset_peak_rss() { std::ofstream("/proc/self/clear_refs") << "5"; }
double peak_rss_mb() {
  std::ifstream in("/proc/self/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::stod(line.substr(6)) / 1024.0;
  return 0.0;
}

struct Accuracy {
  double within1_all = 0, within1_textured = 0, psnr_db = 0;
};

Accuracy accuracy(const sw::SweepResult& r) {
  const auto& w = workload();
  // Border 16 px: reflected windows and the shake's warped margin. The stack is rendered in the
  // sharp texture's units, so no gain is fitted.
  const auto s = psfcam::sweep_score::score_maps(r, w.true_index, w.sharp, 16, false);
  return {s.within1_all, s.within1_textured, s.psnr_db};
}

sw::SweepParams params_for(const std::string& method) {
  sw::SweepParams p;
  p.method = method;
  return p;
}

void BM_Stabilise(benchmark::State& state) {
  const auto frames = unit_frames();
  std::string model;
  for (auto _ : state) {
    auto r = sw::stabilise_stack(frames, sw::StabiliseParams{});
    model = sw::to_string(r.model);
    benchmark::DoNotOptimize(r.frames.data());
  }
  state.SetLabel(model);
}

void BM_AllInFocus(benchmark::State& state) {
  const auto frames = unit_frames();
  sw::AllInFocusResult r;
  for (auto _ : state) {
    r = sw::all_in_focus(frames, {});
    benchmark::DoNotOptimize(r.image.data);
  }
  // The share of pixels whose weights the noise leaves to the coarse tier (0: not computed).
  state.counters["coarse_fraction"] = r.report.metrics.value("coarse_fraction", 0.0);
}

// With the sweep's defaults (its guided filter of the cost slices, 8 px), as a capture runs it.
void BM_IndexMaps(benchmark::State& state) {
  const auto frames = unit_frames();
  const cv::Mat aif = sw::all_in_focus(frames, {}).image;
  const sw::IndexMapParams params = sw::index_map_params(sw::SweepParams{});
  int levels = 0;
  for (auto _ : state) levels = sw::multiscale_index_maps(frames, aif, params).levels_used;
  state.counters["levels"] = levels;
}

void BM_OversegmentAndFill(benchmark::State& state) {
  const auto frames = unit_frames();
  const cv::Mat aif = sw::all_in_focus(frames, {}).image;
  const auto ms = sw::multiscale_index_maps(frames, aif, {});
  for (auto _ : state) {
    const auto seg = sw::oversegment(aif, {});
    benchmark::DoNotOptimize(sw::fill_index_holes(ms.reliable, seg, 10).index.data);
  }
}

// End to end from 16-bit frames: conversion + stabilise + in-focus image + final index map + depth.
void BM_SweepEndToEnd(benchmark::State& state, const std::string& method) {
  const auto& w = workload();
  Accuracy acc;
  double peak = 0;
  for (auto _ : state) {
    reset_peak_rss();
    std::vector<cv::Mat> f(kFrames);
    for (int i = 0; i < kFrames; ++i)
      w.frames16[static_cast<std::size_t>(i)].convertTo(f[static_cast<std::size_t>(i)], CV_32F,
                                                        1.0 / ((1 << kBits) - 1));
    const auto r = sw::run_sweep(std::move(f), w.focus_distance_m, params_for(method));
    peak = peak_rss_mb();
    state.PauseTiming();
    acc = accuracy(r);
    state.ResumeTiming();
  }
  state.counters["peak_rss_MB"] = peak;
  state.counters["within1_all"] = acc.within1_all;
  state.counters["within1_textured"] = acc.within1_textured;
  state.counters["aif_psnr_dB"] = acc.psnr_db;
}

// Per pushed frame; 120 fps needs ≤ 8.3 ms. With the daemon's live settings (the weights' noise
// prefilter on); /1 also makes the stabiliser's per-frame half, as psfcamd's pushes do.
void BM_StreamingPush(benchmark::State& state) {
  const auto& w = workload();
  sw::AllInFocusParams live;
  live.prefilter = true;
  const bool tracking = state.range(0) == 1;
  state.SetLabel(tracking ? "in-focus sums + tracking prep (psfcamd)" : "in-focus sums only");
  sw::StreamingAllInFocus s(kSize, kFrames, kBits, live);
  if (tracking) s.prepare_tracking(sw::StabiliseParams{});
  int i = 0;
  for (auto _ : state) {
    if (i == kFrames) {
      state.PauseTiming();
      s = sw::StreamingAllInFocus(kSize, kFrames, kBits, live);
      if (tracking) s.prepare_tracking(sw::StabiliseParams{});
      i = 0;
      state.ResumeTiming();
    }
    s.push(w.frames16[static_cast<std::size_t>(i)], i);
    ++i;
  }
  state.counters["fps"] =
      benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
  state.counters["buffers_MB"] = s.bytes_allocated() / 1048576.0;
}

// The first frame of a capture, as the daemon meets it: the buffers a finished job freed were
// returned to the kernel (Jobs::release_if_alone), and the live accumulation is set up afresh.
void BM_StreamingFirstPush(benchmark::State& state) {
  const auto& w = workload();
  sw::AllInFocusParams live;
  live.prefilter = true;
  for (auto _ : state) {
    state.PauseTiming();
    psfcam::pipeline::release_freed_buffers();
    auto s = std::make_unique<sw::StreamingAllInFocus>(kSize, kFrames, kBits, live);
    state.ResumeTiming();
    s->push(w.frames16[0], 0);
    state.PauseTiming();
    s.reset();
    state.ResumeTiming();
  }
}

// The 1-minute load average: the machine is shared, so every timing is reported with it.
double load_average() {
  double one = 0.0;
  std::ifstream("/proc/loadavg") >> one;
  return one;
}

double seconds_of(const std::function<void()>& fn) {
  const auto t0 = std::chrono::steady_clock::now();
  fn();
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// Speed/accuracy points for the charts: each configuration run twice, the faster time kept.
int write_chart_points(const std::string& path, const std::string& only) {
  const auto& w = workload();
  struct Config {
    std::string name;
    nlohmann::json params;
  };
  const std::vector<Config> configs = {
      {"zhou (defaults)", nlohmann::json::object()},
      {"zhou k=1", {{"k", 1}}},
      {"zhou k=3", {{"k", 3}}},
      {"zhou k=2", {{"k", 2}}},
      {"zhou min_rise=0 (no abstention)", {{"min_rise", 0}}},
      {"zhou min_rise=0.3", {{"min_rise", 0.3}}},
      {"zhou all levels (eq 6.17 as printed)", {{"min_level_agreement", 0}, {"min_rise", 0}}},
      {"zhou min_level_agreement=0.8", {{"min_level_agreement", 0.8}}},
      {"zhou r=3", {{"r", 3}}},
      {"zhou r=8", {{"r", 8}}},
      {"zhou seg full-res", {{"seg_downscale", 1}}},
      {"zhou seg_downscale=4", {{"seg_downscale", 4}}},
      {"zhou track_features=200", {{"track_features", 200}}},
      {"zhou stabilise=off", {{"stabilise", "off"}}},
      {"zhou similarity=absdiff", {{"similarity", "absdiff"}}},
      {"zhou coarse_d=0 (no coarse tier)", {{"coarse_d", 0}}},
      {"zhou min_evidence=0", {{"min_evidence", 0}}},
      {"zhou fill_refine=0", {{"fill_refine", 0}}},
      {"zhou edge_local=0", {{"edge_local", 0}}},
      {"zhou edge_local_wide=0", {{"edge_local_wide", 0}}},
      {"zhou edge_refine=0 (and both local passes)", {{"edge_refine", 0}}},
      {"zhou index_median=1", {{"index_median", 1}}},
      {"zhou fill_refine=0 edge_refine=0 index_median=1",
       {{"fill_refine", 0}, {"edge_refine", 0}, {"index_median", 1}}},
      {"dog", {{"method", "dog"}}},
      {"dog no median", {{"method", "dog"}, {"dog_median", 1}}},
      {"dog wide window", {{"method", "dog"}, {"dog_aggregate_sigma", 6}}},
  };
  nlohmann::json points = nlohmann::json::array();
  // One untimed run first: the first configuration otherwise pays for the page faults of a cold
  // heap and the OpenCV thread pool's start (0.75–1.06 s against 0.62–0.65 s warm).
  {
    std::vector<cv::Mat> f = unit_frames();
    sw::run_sweep(std::move(f), w.focus_distance_m, sw::parse_sweep_params(nlohmann::json::object()));
  }
  const double load_before = load_average();
  for (const auto& c : configs) {
    if (!only.empty() && c.name.find(only) == std::string::npos) continue;
    const auto p = sw::parse_sweep_params(c.params);
    double best = 1e9, peak = 0;
    sw::SweepResult r;
    for (int rep = 0; rep < 2; ++rep) {
      reset_peak_rss();
      std::vector<cv::Mat> f = unit_frames();
      best = std::min(best, seconds_of([&] { r = sw::run_sweep(std::move(f), w.focus_distance_m, p); }));
      peak = std::max(peak, peak_rss_mb());
    }
    const Accuracy a = accuracy(r);
    nlohmann::json stages = nlohmann::json::object();
    for (const auto& s : r.report["stages"]) stages[s["name"].get<std::string>()] = s["ms"];
    points.push_back({{"config", c.name},
                      {"method", p.method},
                      {"params", c.params},
                      {"seconds", best},
                      {"peak_rss_mb", peak},
                      {"within1_all", a.within1_all},
                      {"within1_textured", a.within1_textured},
                      {"aif_psnr_db", a.psnr_db},
                      {"stage_ms", stages}});
    std::printf("%-22s %6.3f s  within±1 all %.3f textured %.3f  PSNR %.2f dB  peak %.0f MB\n",
                c.name.c_str(), best, a.within1_all, a.within1_textured, a.psnr_db, peak);
  }
  nlohmann::json out = {
      {"workload", {{"frames", kFrames}, {"width", kSize.width}, {"height", kSize.height}, {"bits", kBits}}},
      {"threads", cv::getNumThreads()},
      {"load_average_1min", {load_before, load_average()}},
      {"points", points}};
  std::ofstream(path) << out.dump(2) << "\n";
  return 0;
}

}  // namespace

BENCHMARK(BM_Stabilise)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_AllInFocus)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_IndexMaps)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_OversegmentAndFill)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SweepEndToEnd, zhou, std::string("zhou"))->Unit(benchmark::kMillisecond)->Iterations(3);
BENCHMARK_CAPTURE(BM_SweepEndToEnd, dog, std::string("dog"))->Unit(benchmark::kMillisecond)->Iterations(3);
BENCHMARK(BM_StreamingPush)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_StreamingFirstPush)->Unit(benchmark::kMillisecond)->Iterations(10);

int main(int argc, char** argv) {
  if ((argc == 3 || argc == 4) && std::strcmp(argv[1], "--charts") == 0)
    return write_chart_points(argv[2], argc == 4 ? argv[3] : "");
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
