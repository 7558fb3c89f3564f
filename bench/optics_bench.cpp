// Time to build the PSFs and OTFs a depth search needs: 30 blur sizes (1..30 px diameter) on the
// 1280×1024 reference workload. Reports per-set time and per-kernel time.
#include <benchmark/benchmark.h>

#include <opencv2/core.hpp>

#include "psfcam/optics/prior.hpp"
#include "psfcam/optics/psf.hpp"

namespace {

using namespace psfcam::optics;

constexpr int kBlurSizes = 30;
const cv::Size kImage(1280, 1024);

cv::Mat coded_pattern_13() {
  cv::Mat p(13, 13, CV_32F);
  cv::RNG rng(3);
  for (int i = 0; i < 13; ++i)
    for (int j = 0; j < 13; ++j) p.at<float>(i, j) = rng.uniform(0.0, 1.0) < 0.55 ? 1.0f : 0.0f;
  return p;
}

void report(benchmark::State& state) {
  state.counters["per_kernel"] = benchmark::Counter(
      1e3 / kBlurSizes, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}

void BM_PillboxPsfs30(benchmark::State& state) {
  for (auto _ : state)
    for (int d = 1; d <= kBlurSizes; ++d) benchmark::DoNotOptimize(pillbox_psf(d + 0.5));
  report(state);
}
BENCHMARK(BM_PillboxPsfs30)->Unit(benchmark::kMillisecond);

void BM_AperturePsfs30_13x13(benchmark::State& state) {
  const cv::Mat pattern = coded_pattern_13();
  for (auto _ : state)
    for (int d = 1; d <= kBlurSizes; ++d) benchmark::DoNotOptimize(aperture_psf(pattern, d + 0.5));
  report(state);
}
BENCHMARK(BM_AperturePsfs30_13x13)->Unit(benchmark::kMillisecond);

void BM_DiffractionPsfs30_13x13(benchmark::State& state) {
  const cv::Mat pattern = coded_pattern_13();
  const DiffractionOptics optics;
  for (auto _ : state)
    for (int d = 1; d <= kBlurSizes; ++d) benchmark::DoNotOptimize(diffraction_psf(pattern, d + 0.5, optics));
  report(state);
}
BENCHMARK(BM_DiffractionPsfs30_13x13)->Unit(benchmark::kMillisecond);

void BM_AperturePsfAndOtf30_1280x1024(benchmark::State& state) {
  const cv::Mat pattern = coded_pattern_13();
  for (auto _ : state)
    for (int d = 1; d <= kBlurSizes; ++d)
      benchmark::DoNotOptimize(psf_to_otf(aperture_psf(pattern, d + 0.5), kImage));
  report(state);
}
BENCHMARK(BM_AperturePsfAndOtf30_1280x1024)->Unit(benchmark::kMillisecond);

void BM_Prior_1280x1024(benchmark::State& state) {
  for (auto _ : state) benchmark::DoNotOptimize(prior_power_spectrum(kImage));
}
BENCHMARK(BM_Prior_1280x1024)->Unit(benchmark::kMillisecond);

}  // namespace

BENCHMARK_MAIN();
