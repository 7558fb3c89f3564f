// Rig simulator speed at the reference size (1280×1024): per capture mode, the time to render one
// frame cold (scene levels built, PSFs rasterised, all convolutions), warm (levels cached, a new
// optical state) and cached (a prepared state: only fresh sensor noise, what the mock camera pays
// per frame at up to 120 fps).
#include <benchmark/benchmark.h>

#include <fstream>
#include <opencv2/core.hpp>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/sim/renderer.hpp"
#include "psfcam/sim/rig_renderer.hpp"
#include "psfcam/sim/scene.hpp"
#include "psfcam/sim/sensor.hpp"

namespace {

using namespace psfcam::sim;

nlohmann::json rig(const std::string& name) {
  std::ifstream in(std::string(PSFCAM_SOURCE_DIR) + "/config/rigs/" + name + ".json");
  return nlohmann::json::parse(in);
}

struct ModeCase {
  const char* rig;
  const char* scene;
  bool sweep;
  bool coded;
  bool diffuser;
};

const ModeCase kCases[] = {
    {"sim-voicecoil", "staircase", true, false, false},
    {"sim-lcos", "staircase", false, true, false},
    {"sim-lcos", "staircase", false, true, false},
    {"sim-lcos", "cards", false, false, true},
};
const char* kNames[] = {"sweep", "coded_pair", "coded_single", "diffusion_pair"};

OpticalState state_for(const ModeCase& c, const RigOptics& o, int variant) {
  OpticalState s;
  s.width = o.width;
  s.height = o.height;
  const double focus_mm = c.diffuser ? o.diffuser_distance_mm + 1.5 : 1.0e3 * o.focal_length_mm / 50.0;
  const double p = o.position_for_lens_sensor_mm(image_distance_mm(o.focal_length_mm, focus_mm));
  s.focus_start_mm = p + 0.001 * variant;
  s.focus_end_mm = p + 0.001 * variant + (c.sweep ? 0.0123 : 0.0);  // one sweep step during the exposure
  if (c.coded)
    s.aperture = variant % 2 ? psfcam::optics::circular_transmittance(33, 0.667)
                             : psfcam::optics::levin2007_transmittance();
  s.diffuser_in = c.diffuser;
  return s;
}

void BM_RenderCold(benchmark::State& state) {
  const ModeCase& c = kCases[state.range(0)];
  const auto r = rig(c.rig);
  const RigOptics o = rig_optics_from_json(r);
  int levels = 0;
  for (auto _ : state) {
    SceneRenderer renderer(make_scene(c.scene, r["scene"], o, {o.width, o.height}), o);
    benchmark::DoNotOptimize(renderer.render_signal(state_for(c, o, 0)));
    levels = renderer.last_level_count();
  }
  state.SetLabel(std::string(kNames[state.range(0)]) + " " + c.scene + " levels=" + std::to_string(levels));
}

void BM_RenderWarm(benchmark::State& state) {
  const ModeCase& c = kCases[state.range(0)];
  const auto r = rig(c.rig);
  const RigOptics o = rig_optics_from_json(r);
  SceneRenderer renderer(make_scene(c.scene, r["scene"], o, {o.width, o.height}), o);
  renderer.render_signal(state_for(c, o, 0));
  int variant = 1;
  for (auto _ : state) benchmark::DoNotOptimize(renderer.render_signal(state_for(c, o, variant++)));
  state.SetLabel(std::string(kNames[state.range(0)]) + " new focus/aperture, levels cached");
}

void BM_RenderCached(benchmark::State& state) {
  const ModeCase& c = kCases[state.range(0)];
  auto r = rig(c.rig);
  r["scene"]["name"] = c.scene;
  const RigOptics o = rig_optics_from_json(r);
  const auto renderer = make_rig_renderer(r);
  OpticalState s = state_for(c, o, 0);
  renderer->prepare({s});
  for (auto _ : state) {
    ++s.frame_index;
    benchmark::DoNotOptimize(renderer->render(s));
  }
  state.SetLabel(std::string(kNames[state.range(0)]) + " prepared state + fresh noise");
}

// What the mock camera pays per live sweep frame: the actuator runs at an arbitrary phase to the
// frame clock, so the state falls between two prepared ones and is blended from them, then gets
// fresh noise. Arg: OpenCV threads (1 = the CPU time one frame costs).
void BM_RenderBlendedLive(benchmark::State& state) {
  const ModeCase& c = kCases[0];
  auto r = rig(c.rig);
  r["scene"]["name"] = c.scene;
  const RigOptics o = rig_optics_from_json(r);
  const auto renderer = make_rig_renderer(r);
  const int threads = cv::getNumThreads();
  cv::setNumThreads(static_cast<int>(state.range(0)));
  OpticalState a = state_for(c, o, 0);
  OpticalState b = a;
  b.focus_start_mm += 0.0123;
  b.focus_end_mm += 0.0123;
  renderer->prepare({a, b});
  int i = 0;
  std::uint64_t frame = 0;
  for (auto _ : state) {
    OpticalState s = a;
    const double w = 0.05 + 0.9 * ((++i * 37) % 100) / 100.0;
    s.focus_start_mm += 0.0123 * w;
    s.focus_end_mm += 0.0123 * w;
    s.frame_index = frame++;
    benchmark::DoNotOptimize(renderer->render(s));
  }
  cv::setNumThreads(threads);
  state.SetLabel(std::string("sweep live frame between prepared states, threads=") +
                 std::to_string(state.range(0)));
}

// The sensor model alone on a full frame (Poisson–Gaussian noise, quantisation), on one thread.
void BM_ExposeFullFrame(benchmark::State& state) {
  const SensorModel sensor = sensor_model_from_json(rig("sim-voicecoil"));
  cv::Mat signal(1024, 1280, CV_32F);
  cv::randu(signal, 0.05, 0.9);
  ExposureSettings e;
  e.exposure_us = 8000;
  e.electrons_per_us = sensor.full_well_e / 10000.0;
  const int threads = cv::getNumThreads();
  cv::setNumThreads(1);
  for (auto _ : state) {
    ++e.frame_index;
    benchmark::DoNotOptimize(expose(signal, sensor, e));
  }
  cv::setNumThreads(threads);
  state.SetLabel("1280x1024, physical noise, one thread");
}

}  // namespace

BENCHMARK(BM_RenderCold)->DenseRange(0, 3)->Unit(benchmark::kMillisecond)->Iterations(2);
BENCHMARK(BM_RenderWarm)->DenseRange(0, 3)->Unit(benchmark::kMillisecond)->Iterations(3);
BENCHMARK(BM_RenderCached)->DenseRange(0, 3)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK(BM_ExposeFullFrame)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK(BM_RenderBlendedLive)
    ->Arg(1)
    ->Arg(2)
    ->Unit(benchmark::kMillisecond)
    ->Iterations(180)
    ->UseRealTime();
BENCHMARK_MAIN();
