// The renderer behind the mock camera: the rig profile's "scene" section picks a built-in scene;
// noise-free images are cached per optical state (prepare() renders a planned capture ahead), and
// every frame gets fresh, deterministic sensor noise from (scene seed, frame_index).
#include "psfcam/sim/rig_renderer.hpp"

#include <cstdlib>
#include <list>
#include <map>
#include <mutex>
#include <tuple>

#include "psfcam/sim/renderer.hpp"
#include "psfcam/sim/rig_model.hpp"
#include "psfcam/sim/scene.hpp"
#include "psfcam/sim/sensor.hpp"

namespace psfcam::sim {
namespace {

std::uint64_t hash_pattern(const cv::Mat& m) {
  if (m.empty()) return 0;
  cv::Mat c = m.isContinuous() ? m : m.clone();
  std::uint64_t h = 1469598103934665603ULL ^
                    (static_cast<std::uint64_t>(m.rows) << 32 | static_cast<std::uint64_t>(m.type()));
  const auto* p = c.data;
  for (std::size_t i = 0; i < c.total() * c.elemSize(); ++i) h = (h ^ p[i]) * 1099511628211ULL;
  return h;
}

using StateKey = std::tuple<long long, long long, std::uint64_t, bool, int, int, long long>;

class PhysicalRigRenderer final : public RigRenderer {
 public:
  explicit PhysicalRigRenderer(const nlohmann::json& rig)
      : optics_(rig_optics_from_json(rig)), sensor_(sensor_model_from_json(rig)) {
    scene_params_ =
        rig.contains("scene") && rig["scene"].is_object() ? rig["scene"] : nlohmann::json::object();
    scene_name_ = scene_params_.value("name", std::string("staircase"));
    settings_ = render_settings_from_json(scene_params_);
    const double full_well_exposure_us = scene_params_.value("full_well_exposure_us", 10000.0);
    if (!(full_well_exposure_us > 0)) throw SimError("scene.full_well_exposure_us", "expected a number > 0");
    exposure_.electrons_per_us = sensor_.full_well_e / full_well_exposure_us;
    exposure_.model = noise_model_from_string(scene_params_.value("noise", std::string("physical")));
    exposure_.sigma = scene_params_.value("noise_sigma", -1.0);
    exposure_.seed = scene_params_.value("seed", 1ULL);
    capacity_ = scene_params_.value("cache_frames", 32);
    // Build the scene for the rig's own frame size now so that a bad scene fails at start-up.
    renderer_for({optics_.width, optics_.height});
  }

  cv::Mat render(const OpticalState& state) override {
    std::lock_guard lk(m_);
    const Signal signal = signal_for(state);
    ExposureSettings e = exposure_;
    e.exposure_us = state.exposure_us;
    e.gain_db = state.gain_db;
    e.frame_index = state.frame_index;
    SensorModel sensor = sensor_;
    sensor.bit_depth = state.bit_depth;
    return expose_blend(*signal.a, signal.b != nullptr ? *signal.b : cv::Mat(), signal.w, sensor, e);
  }

  nlohmann::json stats() override {
    std::lock_guard lk(m_);
    return {{"rendered", rendered_}, {"interpolated", interpolated_}, {"cached", cache_.size()}};
  }

  void prepare(const std::vector<OpticalState>& planned) override {
    std::lock_guard lk(m_);
    pinned_.clear();
    for (const auto& s : planned) {
      const StateKey k = key(s);
      pinned_[k] = true;
      signal_for(s);
    }
    // Expose one throwaway frame so that the first live one does not pay for the noise table,
    // the thread pool's start and the allocator's first pages (60 ms at full size).
    if (!planned.empty()) {
      const OpticalState& s = planned.front();
      ExposureSettings e = exposure_;
      e.exposure_us = s.exposure_us;
      e.gain_db = s.gain_db;
      (void)expose(*signal_for(s).a, sensor_, e);
    }
  }

 private:
  SceneRenderer& renderer_for(cv::Size size) {
    if (!renderer_ || renderer_->scene().frame_size != size) {
      renderer_ = std::make_unique<SceneRenderer>(make_scene(scene_name_, scene_params_, optics_, size),
                                                  optics_, settings_);
      cache_.clear();
      lru_.clear();
    }
    return *renderer_;
  }

  StateKey key(const OpticalState& s) {
    const bool dynamic = renderer_for({s.width, s.height}).scene().dynamic();
    return {std::llround(s.focus_start_mm * 1e5),
            std::llround(s.focus_end_mm * 1e5),
            hash_pattern(s.aperture) ^ static_cast<std::uint64_t>(s.aperture.empty() ? 0 : 1),
            s.diffuser_in,
            s.width,
            s.height,
            dynamic ? static_cast<long long>(s.frame_index) : -1};
  }

  // A noise-free image, or two cached ones to blend with weight w on b (b null: a alone).
  struct Signal {
    const cv::Mat* a = nullptr;
    const cv::Mat* b = nullptr;
    double w = 0.0;
  };

  Signal signal_for(const OpticalState& s) {
    const StateKey k = key(s);
    auto it = cache_.find(k);
    if (it != cache_.end()) {
      lru_.remove(k);
      lru_.push_front(k);
      return {&it->second};
    }
    // A blended live state is not cached: the actuator's phase makes it unique, and keeping it
    // would evict useful entries and fault in fresh pages for every frame. The blend is done row
    // by row while the frame is exposed.
    if (const Signal blend = interpolate_prepared(k); blend.a != nullptr) {
      ++interpolated_;
      return blend;
    }
    cv::Mat signal = renderer_for({s.width, s.height}).render_signal(s);
    ++rendered_;
    lru_.push_front(k);
    auto& slot = cache_[k] = signal;
    const Signal out{&slot};
    // Evict the least recently used unpinned entries beyond capacity.
    for (auto r = lru_.rbegin();
         cache_.size() > static_cast<std::size_t>(std::max(capacity_, 1)) && r != lru_.rend();) {
      if (pinned_.count(*r) || *r == k) {
        ++r;
        continue;
      }
      cache_.erase(*r);
      r = std::make_reverse_iterator(lru_.erase(std::next(r).base()));
    }
    return out;
  }

  // A state between two consecutive prepared states of one planned capture (same aperture,
  // diffuser and size) is the linear blend of their noise-free images. Neighbours are taken by
  // exposure start; the planned sweep frames share one exposure travel, and the frames between them
  // and the stationary run-up/run-out states (acceleration) are discarded by the sequencer anyway. The live
  // actuator runs at an arbitrary phase to the camera's frame clock, so its frames fall up to half
  // a step from the planned positions; an exact render of each would take far longer than a frame
  // period at full size. Blending neighbours a step apart is first-order in the focus offset (the
  // exposure integral over a shifted interval). Empty (a null) when there are no such neighbours.
  Signal interpolate_prepared(const StateKey& k) const {
    if (std::get<6>(k) >= 0) return {};  // a moving scene: each frame is rendered exactly
    const long long start = std::get<0>(k);
    const StateKey* below = nullptr;
    const StateKey* above = nullptr;
    for (const auto& [p, on] : pinned_) {
      if (std::get<2>(p) != std::get<2>(k) || std::get<3>(p) != std::get<3>(k) ||
          std::get<4>(p) != std::get<4>(k) || std::get<5>(p) != std::get<5>(k) ||
          std::get<6>(p) != std::get<6>(k))
        continue;
      if (std::get<0>(p) <= start && (!below || std::get<0>(p) > std::get<0>(*below))) below = &p;
      if (std::get<0>(p) >= start && (!above || std::get<0>(p) < std::get<0>(*above))) above = &p;
    }
    if (!below || !above) return {};
    const auto a = cache_.find(*below), b = cache_.find(*above);
    if (a == cache_.end() || b == cache_.end()) return {};
    const long long span = std::get<0>(*above) - std::get<0>(*below);
    if (span == 0) return {&a->second};
    return {&a->second, &b->second,
            static_cast<double>(start - std::get<0>(*below)) / static_cast<double>(span)};
  }

  std::mutex m_;
  std::uint64_t rendered_ = 0, interpolated_ = 0;
  RigOptics optics_;
  SensorModel sensor_;
  std::string scene_name_;
  nlohmann::json scene_params_;
  RenderSettings settings_;
  ExposureSettings exposure_;
  int capacity_ = 32;
  std::unique_ptr<SceneRenderer> renderer_;
  std::map<StateKey, cv::Mat> cache_;
  std::map<StateKey, bool> pinned_;
  std::list<StateKey> lru_;
};

}  // namespace

std::shared_ptr<RigRenderer> make_rig_renderer(const nlohmann::json& rig) {
  return std::make_shared<PhysicalRigRenderer>(rig);
}

}  // namespace psfcam::sim
