// Mock camera: a frame clock at the configured rate (free run), or one exposure per software or
// external trigger; each frame is rendered from the optical state during its exposure (actuator
// position at exposure start and end, LCoS pattern, diffuser) and delivered after readout with a
// sensor timestamp at exposure start. A bounded pool of buffers: when the consumer falls behind the
// frame is dropped and counted as an underrun, and its frame id is skipped (a gap is a drop).
// Timing as a real camera's: a software trigger exposes after a command latency with jitter, an
// external trigger (an edge from the mock trigger io's wiring) after the sensor's own latency, and
// each exposure raises the exposure-active output (the strobe). The sensor clock has its own
// offset and drift from the host's (sensor_clock_offset_ms, sensor_clock_drift_ppm).
//
// "clock": "model" (the default) stamps each frame's arrival on the model's clock (the end of its
// readout), whatever the render took, so a loaded machine does not make the camera deliver late.
// "clock": "real" is a camera for timing the consumer: the pictures are pre-rendered (the planned
// exposures of a capture when the plan hint arrives, any other state the first time it is
// exposed), each frame is a copy of the picture nearest its optical state into a reused host
// image, delivered when its readout ends on the host's steady clock and stamped with the instant
// it was queued. At most "prerender_frames" pictures are held (default 64: 64 × width × height ×
// 2 bytes, 168 MB at 1280 × 1024); a plan with more exposures keeps an evenly spaced subset.
// "buffers" caps the stream's buffers whatever the consumer asks (as a driver's allocator does):
// a frame that finds them all queued is dropped.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <map>
#include <mutex>
#include <random>
#include <set>
#include <thread>
#include <tuple>

#include "mock_common.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace psfcam::drivers::mock {
namespace {

class MockCamera final : public Camera, public ExposurePlanHint {
 public:
  MockCamera(const std::string& name, const nlohmann::json& cfg, std::shared_ptr<World> world)
      : Camera(name), world_(std::move(world)) {
    limits_.max_width = cfg.value("max_width", 1280);
    limits_.max_height = cfg.value("max_height", 1024);
    limits_.min_exposure_us = cfg.value("min_exposure_us", 20.0);
    limits_.max_exposure_us = cfg.value("max_exposure_us", 1e6);
    limits_.max_gain_db = cfg.value("max_gain_db", 24.0);
    limits_.max_frame_rate_hz = cfg.value("max_frame_rate_hz", 120.0);
    limits_.bit_depth = cfg.value("bit_depth", 12);
    settings_.width = limits_.max_width;
    settings_.height = limits_.max_height;
    settings_.bit_depth = limits_.bit_depth;
    readout_ms_ = cfg.value("readout_ms", 1.0);
    const auto faults = cfg.value("faults", nlohmann::json::object());
    for (const auto& id : faults.value("drop_frames", nlohmann::json::array()))
      profile_faults_.drop.insert(id.get<std::uint64_t>());
    disconnect_at_ = faults.value("disconnect_at_frame", std::int64_t{-1});
    stall_at_ = faults.value("stall_at_frame", std::int64_t{-1});
    stall_ms_ = faults.value("stall_ms", 0.0);
    for (const auto& id : faults.value("duplicate_frames", nlohmann::json::array()))
      profile_faults_.duplicate.insert(id.get<std::uint64_t>());
    for (const auto& k : faults.value("miss_triggers", nlohmann::json::array()))
      profile_faults_.miss.insert(k.get<std::uint64_t>());
    // false: a sensor that only streams (as a libcamera one does), with no software trigger.
    has_software_trigger_ = cfg.value("software_trigger", true);
    software_latency_us_ = cfg.value("software_trigger_latency_us", 150.0);
    software_jitter_us_ = cfg.value("software_trigger_jitter_us", 20.0);
    external_latency_us_ = cfg.value("external_trigger_latency_us", 15.0);
    external_jitter_us_ = cfg.value("external_trigger_jitter_us", 1.0);
    clock_offset_ns_ = static_cast<std::int64_t>(cfg.value("sensor_clock_offset_ms", 0.0) * 1e6);
    clock_drift_ = cfg.value("sensor_clock_drift_ppm", 0.0) * 1e-6;
    clock_epoch_ns_ = monotonic_ns();
    parse_stream_settings(cfg);
    if (world_) {
      std::lock_guard lk(world_->wiring_m);
      world_->camera_trigger_in = [this](std::int64_t t) { external_edge(t); };
    }
  }
  ~MockCamera() override {
    if (world_) {
      std::lock_guard lk(world_->wiring_m);
      world_->camera_trigger_in = nullptr;
    }
    stop();
  }
  ExposurePlanHint* plan_hint() override { return world_ && world_->renderer ? this : nullptr; }
  void prepare(const std::vector<PlannedExposure>& plan) override {
    const CameraSettings s = settings();
    std::vector<sim::OpticalState> states;
    for (const auto& e : plan) {
      sim::OpticalState os;
      os.focus_start_mm = e.focus_start_mm;
      os.focus_end_mm = e.focus_end_mm;
      os.exposure_us = e.exposure_us;
      os.gain_db = e.gain_db;
      os.frame_index = e.frame_index;
      os.width = s.width;
      os.height = s.height;
      os.bit_depth = s.bit_depth;
      states.push_back(os);
    }
    if (world_ && world_->renderer) world_->renderer->prepare(states);
    if (real_clock_ && world_ && world_->renderer) prerender(states);
  }

  std::string backend() const override { return "mock"; }
  nlohmann::json describe() const override {
    const auto c = counters();
    std::lock_guard lk(m_);
    return {{"backend", "mock"},
            {"model", "simulated sensor (rendered by the rig simulator)"},
            {"kind", kind()},
            {"capabilities", has_software_trigger_
                                 ? nlohmann::json{"free_run", "software_trigger", "external_trigger",
                                                  "sensor_timestamps", "strobe", "fault_injection"}
                                 : nlohmann::json{"free_run", "external_trigger", "sensor_timestamps",
                                                  "strobe", "fault_injection"}},
            {"limits",
             {{"max_width", limits_.max_width},
              {"max_height", limits_.max_height},
              {"min_exposure_us", limits_.min_exposure_us},
              {"max_exposure_us", limits_.max_exposure_us},
              {"max_gain_db", limits_.max_gain_db},
              {"max_frame_rate_hz", limits_.max_frame_rate_hz},
              {"bit_depth", limits_.bit_depth}}},
            {"counters",
             {{"delivered", c.delivered},
              {"dropped", c.dropped},
              {"underruns", c.underruns},
              {"missing_packets", c.missing_packets},
              {"resent_packets", c.resent_packets},
              {"timeouts", c.timeouts},
              {"triggers_missed", triggers_missed_}}},
            {"renderer", world_ && world_->renderer ? world_->renderer->stats() : nlohmann::json()},
            {"clock", real_clock_ ? "real" : "model"},
            {"prerendered", prerendered_count()},
            {"buffers", capacity_},
            {"connected", connected_},
            {"streaming", streaming_.load()}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return settings_json(settings_);
  }
  static nlohmann::json settings_json(const CameraSettings& s) {
    return {{"width", s.width},
            {"height", s.height},
            {"bit_depth", s.bit_depth},
            {"exposure_us", s.exposure_us},
            {"gain_db", s.gain_db},
            {"frame_rate_hz", s.frame_rate_hz},
            {"trigger", to_string(s.trigger)},
            {"trigger_source", s.trigger_source}};
  }
  void set(const nlohmann::json& s) override {
    reject_unknown(name(), s,
                   {"width", "height", "exposure_us", "gain_db", "frame_rate_hz", "trigger", "trigger_source",
                    "inject_fault"});
    if (s.contains("inject_fault")) {
      if (!s["inject_fault"].is_string())
        throw DeviceError(ErrorKind::invalid_setting, name(), "inject_fault: expected a string",
                          "inject_fault");
      const std::string f = s["inject_fault"];
      set_hung(f == "hang");
      if (f == "hang") return;
      std::lock_guard lk(m_);
      if (f == "disconnect")
        connected_ = false;
      else if (f == "drop_next")
        drop_ids_.insert(next_id_);
      else if (f == "duplicate_next")
        duplicate_ids_.insert(next_id_);
      else if (f == "miss_next_trigger")
        miss_triggers_.insert(trigger_count_ + 1);
      else if (f == "none")
        connected_ = true;
      else
        throw DeviceError(
            ErrorKind::invalid_setting, name(),
            "inject_fault: expected disconnect, drop_next, duplicate_next, miss_next_trigger, hang or none",
            "inject_fault");
      cv_.notify_all();
      return;
    }
    CameraSettings next = settings();
    if (s.contains("width")) next.width = integer_in(name(), s, "width", 16, limits_.max_width);
    if (s.contains("height")) next.height = integer_in(name(), s, "height", 16, limits_.max_height);
    if (s.contains("exposure_us"))
      next.exposure_us =
          number_in(name(), s, "exposure_us", limits_.min_exposure_us, limits_.max_exposure_us);
    if (s.contains("gain_db")) next.gain_db = number_in(name(), s, "gain_db", 0, limits_.max_gain_db);
    if (s.contains("frame_rate_hz"))
      next.frame_rate_hz = number_in(name(), s, "frame_rate_hz", 0.1, limits_.max_frame_rate_hz);
    if (s.contains("trigger")) {
      const auto m = s["trigger"].is_string() ? trigger_mode_from_string(s["trigger"]) : std::nullopt;
      if (!m)
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          "trigger: expected free_run, software or external", "trigger");
      next.trigger = *m;
    }
    if (s.contains("trigger_source")) {
      if (!s["trigger_source"].is_string())
        throw DeviceError(ErrorKind::invalid_setting, name(), "trigger_source: expected a string",
                          "trigger_source");
      next.trigger_source = s["trigger_source"];
    }
    configure(next);
  }
  void connect() override {
    std::lock_guard lk(m_);
    connected_ = true;
  }
  void disconnect() override {
    set_hung(false);
    stop();
    std::lock_guard lk(m_);
    connected_ = false;
  }
  // A hung device (inject_fault "hang") blocks whoever asks it whether it is connected, as a
  // driver stuck in a kernel call would, until the fault is cleared or the device is disconnected.
  bool connected() const override {
    {
      std::unique_lock hl(hang_m_);
      hang_cv_.wait(hl, [&] { return !hung_; });
    }
    std::lock_guard lk(m_);
    return connected_;
  }
  CameraLimits limits() const override { return limits_; }
  CameraSettings settings() const override {
    std::lock_guard lk(m_);
    return settings_;
  }
  void configure(const CameraSettings& s) override {
    auto bad = [&](const std::string& field, const std::string& msg) {
      throw DeviceError(ErrorKind::invalid_setting, name(), field + ": " + msg, field);
    };
    if (s.width < 16 || s.width > limits_.max_width)
      bad("width", "outside [16, " + std::to_string(limits_.max_width) + "]");
    if (s.height < 16 || s.height > limits_.max_height)
      bad("height", "outside [16, " + std::to_string(limits_.max_height) + "]");
    if (!(s.frame_rate_hz > 0 && s.frame_rate_hz <= limits_.max_frame_rate_hz))
      bad("frame_rate_hz", "outside (0, " + std::to_string(limits_.max_frame_rate_hz) + "]");
    if (!(s.exposure_us >= limits_.min_exposure_us && s.exposure_us <= limits_.max_exposure_us))
      bad("exposure_us", "outside [" + std::to_string(limits_.min_exposure_us) + ", " +
                             std::to_string(limits_.max_exposure_us) + "]");
    if (s.trigger == TriggerMode::free_run && s.exposure_us > 1e6 / s.frame_rate_hz)
      bad("exposure_us", "longer than the frame period at " + std::to_string(s.frame_rate_hz) + " fps");
    if (!(s.gain_db >= 0 && s.gain_db <= limits_.max_gain_db))
      bad("gain_db", "outside [0, " + std::to_string(limits_.max_gain_db) + "]");
    std::lock_guard lk(m_);
    settings_ = s;
    settings_.bit_depth = limits_.bit_depth;
  }

  void start(std::size_t buffer_count) override {
    stop();
    std::lock_guard lk(m_);
    require_connected(name(), connected_);
    capacity_ = std::max<std::size_t>(1, buffer_count);
    if (max_buffers_ > 0) capacity_ = std::min(capacity_, max_buffers_);
    // Host images for the frames the queue and the consumer hold: allocated and their pages
    // touched before the stream (a real driver's ring is), kept while the size stays.
    const std::size_t images = real_clock_ ? capacity_ + 2 : 0;
    if (host_images_.size() != images ||
        (images > 0 && host_images_.front().size() != cv::Size(settings_.width, settings_.height))) {
      host_images_.assign(images, cv::Mat());
      for (auto& m : host_images_) {
        m.create(settings_.height, settings_.width, CV_16UC1);
        m.setTo(0);
      }
    }
    queue_.clear();
    trigger_at_.clear();
    trigger_count_ = 0;
    // Frame ids restart with each stream (as GigE Vision block ids do), and the profile's faults
    // apply to every stream.
    next_id_ = 1;
    drop_ids_.insert(profile_faults_.drop.begin(), profile_faults_.drop.end());
    duplicate_ids_.insert(profile_faults_.duplicate.begin(), profile_faults_.duplicate.end());
    miss_triggers_.insert(profile_faults_.miss.begin(), profile_faults_.miss.end());
    frame_index_ = 0;
    streaming_ = true;
    thread_ = std::thread([this] { run(); });
  }
  void stop() override {
    streaming_ = false;
    cv_.notify_all();
    if (thread_.joinable()) thread_.join();
  }
  bool streaming() const override { return streaming_; }
  void software_trigger() override {
    if (!has_software_trigger_)
      throw DeviceError(ErrorKind::unsupported, name(), name() + ": this camera has no software trigger");
    std::lock_guard lk(m_);
    if (settings_.trigger != TriggerMode::software) return;  // the sensor listens to its line only
    accept_trigger(monotonic_ns() + delay_ns(software_latency_us_, software_jitter_us_));
  }
  std::optional<Frame> wait_frame(std::chrono::milliseconds timeout) override {
    std::unique_lock lk(m_);
    const bool ready = frame_cv_.wait_for(lk, timeout, [&] { return !queue_.empty() || !connected_; });
    if (!connected_) throw DeviceError(ErrorKind::lost, name(), name() + " stopped responding (link lost)");
    if (!ready) {
      ++counters_.timeouts;
      return std::nullopt;
    }
    Frame f = std::move(queue_.front());
    queue_.pop_front();
    return f;
  }
  CameraCounters counters() const override {
    std::lock_guard lk(m_);
    return counters_;
  }

 private:
  // A trigger edge on the camera's line input at t (from the wiring).
  void external_edge(std::int64_t t) {
    std::lock_guard lk(m_);
    if (!streaming_ || settings_.trigger != TriggerMode::external) return;
    accept_trigger(t + delay_ns(external_latency_us_, external_jitter_us_));
  }
  void accept_trigger(std::int64_t exposure_at) {
    if (miss_triggers_.erase(++trigger_count_) > 0) {
      ++triggers_missed_;
      return;
    }
    trigger_at_.push_back(exposure_at);
    cv_.notify_all();
  }
  std::int64_t delay_ns(double latency_us, double jitter_us) {
    std::normal_distribution<double> jitter(0.0, jitter_us);
    return static_cast<std::int64_t>(std::max(0.0, latency_us + (jitter_us > 0 ? jitter(rng_) : 0.0)) * 1e3);
  }
  // The next triggered exposure start, or nullopt (not streaming, or no trigger within 20 ms). A
  // trigger during the previous exposure is missed, as on a sensor without overlapped exposure.
  std::optional<std::int64_t> next_trigger(std::int64_t busy_until) {
    std::unique_lock lk(m_);
    cv_.wait_for(lk, std::chrono::milliseconds(20), [&] { return !trigger_at_.empty() || !streaming_; });
    if (!streaming_ || trigger_at_.empty()) return std::nullopt;
    const std::int64_t t = trigger_at_.front();
    trigger_at_.pop_front();
    if (t < busy_until) {
      ++triggers_missed_;
      return std::nullopt;
    }
    return t;
  }
  // The stream's frame loop: each pass exposes at the next clock tick (free run) or accepted trigger,
  // waits out the exposure and readout, then delivers, drops or loses the frame as its faults say.
  void run() {
    const CameraSettings s = settings();
    const auto period_ns = static_cast<std::int64_t>(1e9 / s.frame_rate_hz);
    const auto exposure_ns = static_cast<std::int64_t>(s.exposure_us * 1e3);
    std::int64_t next = monotonic_ns() + period_ns / 4, busy_until = 0;
    while (streaming_) {
      if (s.trigger != TriggerMode::free_run) {
        const auto t = next_trigger(busy_until);
        if (!t) continue;
        next = *t;
      }
      sleep_until_monotonic(next);
      const std::int64_t t0 = next;
      busy_until = t0 + exposure_ns;
      if (world_) world_->camera_exposed(t0);
      next += period_ns;
      // Exposure and readout happen in real time; render once the exposure window is over.
      const std::int64_t ready_at = t0 + exposure_ns + static_cast<std::int64_t>(readout_ms_ * 1e6);
      sleep_until_monotonic(ready_at);
      const std::optional<FrameFaults> faults = take_frame_id();
      if (!faults) continue;
      if (faults->disconnect) {
        lose_link();
        continue;
      }
      if (faults->stall)
        std::this_thread::sleep_for(std::chrono::microseconds(static_cast<std::int64_t>(stall_ms_ * 1e3)));
      const sim::OpticalState os = optical_state(s, t0, exposure_ns);
      if (faults->drop) {
        std::lock_guard lk(m_);
        ++counters_.dropped;
        continue;
      }
      deliver(
          real_clock_ ? real_out(s, os, faults->id) : read_out(s, os, faults->id, ready_at, faults->stall),
          faults->duplicate);
    }
  }

  // Sleeps until the host monotonic clock reaches t_ns (returns at once when it has).
  static void sleep_until_monotonic(std::int64_t t_ns) {
    if (const std::int64_t now = monotonic_ns(); t_ns > now)
      std::this_thread::sleep_for(std::chrono::nanoseconds(t_ns - now));
  }

  // A frame's id and the faults the profile or an injection set for it.
  struct FrameFaults {
    std::uint64_t id = 0;
    bool drop = false, disconnect = false, stall = false, duplicate = false;
  };

  // Takes the next frame id with its faults; nullopt (waking the consumer) when the link is down.
  std::optional<FrameFaults> take_frame_id() {
    std::lock_guard lk(m_);
    if (!connected_) {
      frame_cv_.notify_all();
      return std::nullopt;
    }
    FrameFaults f;
    f.id = next_id_++;
    f.drop = drop_ids_.erase(f.id) > 0;
    f.duplicate = duplicate_ids_.erase(f.id) > 0;
    f.disconnect = disconnect_at_ >= 0 && static_cast<std::int64_t>(frame_index_) == disconnect_at_;
    f.stall = stall_at_ >= 0 && static_cast<std::int64_t>(frame_index_) == stall_at_;
    return f;
  }

  // The profile's disconnect_at_frame: the link drops once, and the consumer is woken to see it.
  void lose_link() {
    std::lock_guard lk(m_);
    connected_ = false;
    disconnect_at_ = -1;
    frame_cv_.notify_all();
  }

  // The optical state during the exposure from t0 (actuator at its start and end, LCoS pattern,
  // diffuser); takes the next frame index.
  sim::OpticalState optical_state(const CameraSettings& s, std::int64_t t0, std::int64_t exposure_ns) {
    sim::OpticalState os;
    os.exposure_us = s.exposure_us;
    os.gain_db = s.gain_db;
    os.frame_index = frame_index_++;
    os.exposure_start_ns = t0;
    os.width = s.width;
    os.height = s.height;
    os.bit_depth = s.bit_depth;
    if (world_ && world_->focus) {
      os.focus_start_mm = true_position_at(*world_->focus, t0);
      os.focus_end_mm = true_position_at(*world_->focus, t0 + exposure_ns);
    }
    if (world_ && world_->aperture)
      std::tie(os.aperture, os.aperture_slot) = pattern_at(*world_->aperture, t0);
    if (world_ && world_->diffuser) os.diffuser_in = diffuser_in_at(*world_->diffuser, t0);
    return os;
  }

  // The frame rendered from its optical state, with its sensor timestamp and host arrival time.
  Frame read_out(const CameraSettings& s, const sim::OpticalState& os, std::uint64_t id,
                 std::int64_t ready_at, bool stall) {
    Frame f;
    f.image = world_ && world_->renderer ? world_->renderer->render(os)
                                         : cv::Mat(s.height, s.width, CV_16UC1, cv::Scalar(0));
    stamp(f, s, os, id);
    // The frame reaches the host when a real camera's would: at the end of its exposure and
    // readout, plus an injected stall. The time the simulation spends rendering the picture is
    // not the camera's, so a loaded machine does not make the simulated camera deliver late.
    const std::int64_t arrived = ready_at + (stall ? static_cast<std::int64_t>(stall_ms_ * 1e6) : 0);
    f.host_monotonic_ns = std::min(arrived, monotonic_ns());
    f.host_realtime_ns = realtime_ns() - (monotonic_ns() - f.host_monotonic_ns);
    return f;
  }

  // "clock": "real": the pre-rendered picture copied into a free host image, stamped now (after
  // the readout, and any stall, have passed on the host's clock).
  Frame real_out(const CameraSettings& s, const sim::OpticalState& os, std::uint64_t id) {
    Frame f;
    const cv::Mat picture = world_ && world_->renderer ? prerendered(os) : cv::Mat();
    cv::Mat image = free_host_image();
    if (picture.empty()) {
      image.create(s.height, s.width, CV_16UC1);
      image.setTo(0);
    } else {
      picture.copyTo(image);
    }
    f.image = image;
    stamp(f, s, os, id);
    f.host_monotonic_ns = monotonic_ns();
    f.host_realtime_ns = realtime_ns();
    return f;
  }

  // A host image nobody holds any more (queued frames and the consumer's hold theirs), or a new
  // one when the consumer keeps them all.
  cv::Mat free_host_image() {
    for (std::size_t i = 0; i < host_images_.size(); ++i) {
      cv::Mat& m = host_images_[(host_next_ + i) % host_images_.size()];
      if (m.u && m.u->refcount == 1) {
        host_next_ = (host_next_ + i + 1) % host_images_.size();
        return m;
      }
    }
    return {};
  }

  void stamp(Frame& f, const CameraSettings& s, const sim::OpticalState& os, std::uint64_t id) const {
    const std::int64_t t0 = os.exposure_start_ns;
    f.frame_id = id;
    f.sensor_timestamp_ns =
        t0 + clock_offset_ns_ +
        static_cast<std::int64_t>(clock_drift_ * static_cast<double>(t0 - clock_epoch_ns_));
    f.exposure_us = s.exposure_us;
    f.gain_db = s.gain_db;
  }

  // The profile's "clock", "buffers" and "prerender_frames", each refused naming its field.
  void parse_stream_settings(const nlohmann::json& cfg) {
    const auto field = [&](const char* key) { return "devices." + name() + "." + key; };
    if (cfg.contains("clock")) {
      const auto& c = cfg["clock"];
      if (c != "model" && c != "real")
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          field("clock") + ": expected \"model\" (the default) or \"real\"", field("clock"));
      real_clock_ = c == "real";
    }
    // Bounded before anything is allocated: each buffer and each picture holds a whole frame.
    const auto count = [&](const char* key, std::size_t fallback, std::int64_t most) {
      if (!cfg.contains(key)) return fallback;
      const auto& v = cfg[key];
      if (!v.is_number_integer() || v.get<std::int64_t>() < 1 || v.get<std::int64_t>() > most)
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          field(key) + ": expected an integer in [1, " + std::to_string(most) + "]",
                          field(key));
      return static_cast<std::size_t>(v.get<std::int64_t>());
    };
    max_buffers_ = count("buffers", 0, 1024);
    prerender_cap_ = count("prerender_frames", 64, 1000);
  }

  // The plan's exposures rendered once (at most prerender_cap_ of them, evenly spaced), kept while
  // the next plan is the same; the pictures a previous plan left for other states are dropped.
  void prerender(const std::vector<sim::OpticalState>& states) {
    std::vector<std::size_t> pick;
    const std::size_t n = states.size(), cap = std::max<std::size_t>(prerender_cap_, 1);
    for (std::size_t i = 0; i < std::min(n, cap); ++i)
      pick.push_back(n <= cap || cap == 1 ? i : (i * (n - 1) + (cap - 1) / 2) / (cap - 1));
    std::lock_guard lk(prerender_m_);
    if (same_plan(states)) return;
    planned_.clear();
    first_use_.clear();
    first_use_order_.clear();
    for (const std::size_t i : pick)
      planned_.push_back({0.5 * (states[i].focus_start_mm + states[i].focus_end_mm), states[i].width,
                          states[i].height, world_->renderer->render(states[i])});
    std::sort(planned_.begin(), planned_.end(),
              [](const auto& a, const auto& b) { return a.focus_mm < b.focus_mm; });
    // A state is taken for its nearest planned picture within the widest gap between two of them.
    planned_reach_mm_ = 1e-3;
    for (std::size_t i = 1; i < planned_.size(); ++i)
      planned_reach_mm_ = std::max(planned_reach_mm_, planned_[i].focus_mm - planned_[i - 1].focus_mm);
    planned_states_ = states;
  }

  bool same_plan(const std::vector<sim::OpticalState>& states) const {
    if (states.size() != planned_states_.size() || planned_.empty()) return false;
    for (std::size_t i = 0; i < states.size(); ++i) {
      const auto &a = states[i], &b = planned_states_[i];
      if (a.focus_start_mm != b.focus_start_mm || a.focus_end_mm != b.focus_end_mm ||
          a.exposure_us != b.exposure_us || a.gain_db != b.gain_db || a.frame_index != b.frame_index ||
          a.width != b.width || a.height != b.height || a.bit_depth != b.bit_depth)
        return false;
    }
    return true;
  }

  // The picture for an exposure: the planned one nearest its mid-exposure position (open aperture,
  // diffuser out, the same size), else the one rendered the first time this state was exposed
  // (position to 0.1 um, the pattern shown (its slot and buffer), the diffuser, the size).
  cv::Mat prerendered(const sim::OpticalState& os) {
    const double mid = 0.5 * (os.focus_start_mm + os.focus_end_mm);
    std::lock_guard lk(prerender_m_);
    if (os.aperture.empty() && !os.diffuser_in && !planned_.empty() && planned_.front().width == os.width &&
        planned_.front().height == os.height) {
      auto it = std::lower_bound(planned_.begin(), planned_.end(), mid,
                                 [](const Picture& p, double x) { return p.focus_mm < x; });
      if (it == planned_.end() ||
          (it != planned_.begin() && mid - std::prev(it)->focus_mm < it->focus_mm - mid))
        it = std::prev(it);
      if (std::abs(it->focus_mm - mid) <= planned_reach_mm_) return it->image;
    }
    const FirstUseKey k{
        std::llround(mid * 1e4), os.aperture_slot, reinterpret_cast<std::uintptr_t>(os.aperture.data),
        os.diffuser_in,          os.width,         os.height};
    if (const auto it = first_use_.find(k); it != first_use_.end()) return it->second;
    cv::Mat picture = world_->renderer->render(os);
    first_use_[k] = picture;
    first_use_order_.push_back(k);
    while (first_use_order_.size() > 1 && planned_.size() + first_use_.size() > prerender_cap_) {
      first_use_.erase(first_use_order_.front());
      first_use_order_.pop_front();
    }
    return picture;
  }

  std::size_t prerendered_count() const {
    std::lock_guard lk(prerender_m_);
    return planned_.size() + first_use_.size();
  }

  // Queues the frame for wait_frame, or drops it as an underrun when every buffer is full.
  void deliver(Frame f, bool duplicate) {
    std::lock_guard lk(m_);
    if (queue_.size() >= capacity_) {
      ++counters_.underruns;
      ++counters_.dropped;
      return;
    }
    if (duplicate) queue_.push_back(f);  // the same buffer delivered twice (a driver fault)
    queue_.push_back(std::move(f));
    ++counters_.delivered;
    frame_cv_.notify_all();
  }

  void set_hung(bool hung) {
    std::lock_guard hl(hang_m_);
    hung_ = hung;
    hang_cv_.notify_all();
  }

  mutable std::mutex m_;
  std::condition_variable cv_, frame_cv_;
  mutable std::mutex hang_m_;
  mutable std::condition_variable hang_cv_;
  bool hung_ = false;
  std::shared_ptr<World> world_;
  CameraLimits limits_;
  CameraSettings settings_;
  CameraCounters counters_;
  std::deque<Frame> queue_;
  std::size_t capacity_ = 8;
  std::thread thread_;
  std::atomic<bool> streaming_{false};
  bool connected_ = true;
  std::uint64_t next_id_ = 1, frame_index_ = 0, trigger_count_ = 0, triggers_missed_ = 0;
  std::deque<std::int64_t> trigger_at_;  // exposure starts of accepted triggers
  std::set<std::uint64_t> drop_ids_, duplicate_ids_, miss_triggers_;
  struct {
    std::set<std::uint64_t> drop, duplicate, miss;
  } profile_faults_;
  double software_latency_us_ = 150, software_jitter_us_ = 20, external_latency_us_ = 15,
         external_jitter_us_ = 1;
  std::int64_t clock_offset_ns_ = 0, clock_epoch_ns_ = 0;
  double clock_drift_ = 0;
  bool has_software_trigger_ = true;
  std::mt19937 rng_{17};
  std::int64_t disconnect_at_ = -1, stall_at_ = -1;
  double stall_ms_ = 0, readout_ms_ = 1.0;
  // "clock": "real" (see the top of the file).
  bool real_clock_ = false;
  std::size_t max_buffers_ = 0, prerender_cap_ = 64;
  std::vector<cv::Mat> host_images_;  // the stream thread's own
  std::size_t host_next_ = 0;
  struct Picture {
    double focus_mm = 0;
    int width = 0, height = 0;
    cv::Mat image;
  };
  using FirstUseKey = std::tuple<long long, int, std::uintptr_t, bool, int, int>;
  mutable std::mutex prerender_m_;
  std::vector<Picture> planned_;  // by focus_mm
  double planned_reach_mm_ = 0;
  std::vector<sim::OpticalState> planned_states_;
  std::map<FirstUseKey, cv::Mat> first_use_;
  std::deque<FirstUseKey> first_use_order_;
};

}  // namespace

std::unique_ptr<Camera> make_camera(const std::string& name, const nlohmann::json& cfg,
                                    std::shared_ptr<World> world) {
  return std::make_unique<MockCamera>(name, cfg, std::move(world));
}

}  // namespace psfcam::drivers::mock
