// libcamera camera and its VCM, over the CameraSession seam. A pump thread keeps the request
// queue full: each completed frame is handed to a bounded queue (underrun when full) and a new
// request is queued with the controls meant for the frame it will produce, L frames ahead
// (L measured per control from the metadata).
#include "psfcam/drivers/libcamera/libcamera_camera.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <map>
#include <mutex>
#include <thread>

namespace psfcam::drivers::libcamera_backend {
namespace {

// The lens of one camera, shared between the camera (which sends LensPosition per request) and
// the FocusActuator facade. Positions in dioptres; a move is a constant-speed ramp.
struct LensChannel {
  std::mutex m;
  bool present = false, camera_connected = false;
  double min_d = 0, max_d = 0;
  std::int64_t t0_ns = 0;
  double p0 = 0, p1 = 0, speed = 1;
  double measured = 0;
  std::int64_t measured_ns = 0;
  std::deque<std::pair<double, std::int64_t>> history;  // the last frames' (dioptres, instant)
  std::uint64_t moves = 0;
  // From a move command to the first frame whose request can carry it (while streaming; the
  // camera updates it): a move's ramp starts then, so no frame shows a position it did not have.
  std::int64_t latency_ns = 0;

  double at(std::int64_t t) const {
    if (t <= t0_ns || speed <= 0) return p0;
    const double d = p1 - p0, s = speed * static_cast<double>(t - t0_ns) * 1e-9;
    return s >= std::abs(d) ? p1 : p0 + (d >= 0 ? s : -s);
  }
  std::int64_t end_ns() const { return t0_ns + static_cast<std::int64_t>(std::abs(p1 - p0) / speed * 1e9); }
};

std::mutex g_lens_m;
std::map<std::string, std::weak_ptr<LensChannel>> g_lenses;

class LibcameraCamera final : public Camera {
 public:
  LibcameraCamera(const std::string& name, const nlohmann::json& cfg, std::unique_ptr<CameraSession> session)
      : Camera(name),
        session_(std::move(session)),
        lens_(std::make_shared<LensChannel>()),
        exposure_latency_(latency_cfg(cfg, "exposure", 2)),
        gain_latency_(latency_cfg(cfg, "gain", 1)),
        lens_latency_(latency_cfg(cfg, "lens", 1)) {
    id_ = cfg.value("id", std::string());
    role_ = cfg.value("role", std::string("raw"));
    if (role_ != "raw" && role_ != "mono")
      throw DeviceError(ErrorKind::invalid_setting, name,
                        "devices." + name + ".role: expected \"raw\" or \"mono\"", "role");
    std::lock_guard lk(g_lens_m);
    g_lenses[id_] = lens_;
    g_lenses[""] = lens_;  // "the only camera" for a lens entry without camera_id
  }
  ~LibcameraCamera() override {
    stop();
    session_->close();
  }

  std::string backend() const override { return "libcamera"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    return {{"backend", "libcamera"},
            {"model", info_.model},
            {"kind", kind()},
            {"id", info_.id},
            {"capabilities",
             {"free_run", "sensor_timestamps", "per_frame_controls", "frame_metadata",
              info_.has_lens ? "lens" : "no_lens"}},
            {"limits",
             {{"max_width", limits_.max_width},
              {"max_height", limits_.max_height},
              {"min_exposure_us", limits_.min_exposure_us},
              {"max_exposure_us", limits_.max_exposure_us},
              {"max_gain_db", limits_.max_gain_db},
              {"max_frame_rate_hz", limits_.max_frame_rate_hz},
              {"bit_depth", limits_.bit_depth},
              {"pixel_formats", info_.pixel_formats}}},
            {"control_latency_frames",
             {{"exposure", exposure_latency_.latency_frames()},
              {"gain", gain_latency_.latency_frames()},
              {"lens", lens_latency_.latency_frames()},
              {"measured_changes",
               exposure_latency_.samples() + gain_latency_.samples() + lens_latency_.samples()}}},
            {"stream",
             {{"pixel_format", format_.pixel_format}, {"width", format_.width}, {"height", format_.height}}},
            {"counters",
             {{"delivered", counters_.delivered},
              {"dropped", counters_.dropped},
              {"underruns", counters_.underruns},
              {"missing_packets", 0},
              {"resent_packets", 0},
              {"timeouts", counters_.timeouts},
              {"failed_requests", failed_}}},
            {"connected", connected_ && !lost_},
            {"streaming", streaming_.load()}};
  }
  nlohmann::json get() const override {
    const CameraSettings s = settings();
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
    if (!s.is_object()) bad("settings", "expected an object");
    CameraSettings next = settings();
    for (const auto& [k, v] : s.items()) {
      if (k == "trigger") {
        if (v != "free_run") bad("trigger", "libcamera streams free-running only (no trigger input)");
        continue;
      }
      if (!v.is_number())
        bad(k,
            "unknown setting or not a number (known: width, height, bit_depth, exposure_us, "
            "gain_db, frame_rate_hz, trigger)");
      if ((k == "width" || k == "height" || k == "bit_depth") &&
          !(v.get<double>() >= 0 && v.get<double>() <= (1 << 20) &&
            std::floor(v.get<double>()) == v.get<double>()))
        bad(k, "expected a whole number of at most 2^20");  // checked before the cast to int
      if (k == "width")
        next.width = v.get<int>();
      else if (k == "height")
        next.height = v.get<int>();
      else if (k == "bit_depth")
        next.bit_depth = v.get<int>();
      else if (k == "exposure_us")
        next.exposure_us = v.get<double>();
      else if (k == "gain_db")
        next.gain_db = v.get<double>();
      else if (k == "frame_rate_hz")
        next.frame_rate_hz = v.get<double>();
      else
        bad(k, "unknown setting");
    }
    configure(next);
  }
  void connect() override {
    stop();
    SensorInfo info;
    try {
      session_->close();
      info = session_->open(id_);
    } catch (const std::exception& e) {
      throw DeviceError(ErrorKind::lost, name(),
                        name() + ": cannot open libcamera camera '" + id_ + "': " + e.what());
    }
    std::lock_guard lk(m_);
    info_ = info;
    limits_.max_width = info.max_width;
    limits_.max_height = info.max_height;
    limits_.min_exposure_us = info.min_exposure_us;
    limits_.max_exposure_us = info.max_exposure_us;
    limits_.max_gain_db = 20 * std::log10(std::max(1.0f, info.max_gain));
    limits_.bit_depth = info.bit_depth;
    limits_.max_frame_rate_hz = info.max_frame_rate_hz;
    if (!have_settings_) {
      settings_.width = info.max_width;
      settings_.height = info.max_height;
      settings_.bit_depth = info.bit_depth;
      settings_.exposure_us =
          std::clamp(settings_.exposure_us, limits_.min_exposure_us, limits_.max_exposure_us);
      settings_.frame_rate_hz = 30;
      have_settings_ = true;
    }
    {
      std::lock_guard ll(lens_->m);
      lens_->present = info.has_lens;
      lens_->min_d = info.min_dioptre;
      lens_->max_d = info.max_dioptre;
      lens_->camera_connected = true;
    }
    connected_ = true;
    lost_ = false;
  }
  void disconnect() override {
    stop();
    session_->close();
    std::lock_guard lk(m_);
    connected_ = false;
    std::lock_guard ll(lens_->m);
    lens_->camera_connected = false;
  }
  bool connected() const override {
    std::lock_guard lk(m_);
    return connected_ && !lost_;
  }
  CameraLimits limits() const override {
    std::lock_guard lk(m_);
    return limits_;
  }
  CameraSettings settings() const override {
    std::lock_guard lk(m_);
    return settings_;
  }
  void configure(const CameraSettings& s) override {
    const CameraLimits l = limits();
    if (s.width < 16 || s.width > l.max_width)
      bad("width", "outside [16, " + std::to_string(l.max_width) + "]");
    if (s.height < 16 || s.height > l.max_height)
      bad("height", "outside [16, " + std::to_string(l.max_height) + "]");
    if (!(s.exposure_us >= l.min_exposure_us && s.exposure_us <= l.max_exposure_us))
      bad("exposure_us",
          "outside [" + std::to_string(l.min_exposure_us) + ", " + std::to_string(l.max_exposure_us) + "]");
    if (!(s.gain_db >= 0 && s.gain_db <= l.max_gain_db))
      bad("gain_db", "outside [0, " + std::to_string(l.max_gain_db) + "]");
    if (!(s.frame_rate_hz > 0 && s.frame_rate_hz <= l.max_frame_rate_hz))
      bad("frame_rate_hz", "outside (0, max]");
    if (s.exposure_us > 1e6 / s.frame_rate_hz) bad("exposure_us", "longer than the frame period");
    if (s.trigger != TriggerMode::free_run) bad("trigger", "libcamera streams free-running only");
    std::lock_guard lk(m_);
    if (streaming_ &&
        (s.width != settings_.width || s.height != settings_.height || s.bit_depth != settings_.bit_depth))
      throw DeviceError(ErrorKind::busy, name(),
                        name() + ": stop the stream to change geometry or bit depth");
    settings_ = s;  // exposure, gain and rate go out with the next requests
  }

  void start(std::size_t buffer_count) override {
    stop();
    CameraSettings s;
    {
      std::lock_guard lk(m_);
      if (!connected_ || lost_)
        throw DeviceError(ErrorKind::not_connected, name(), name() + " is not connected");
      s = settings_;
    }
    StreamFormat f;
    try {
      f = session_->configure(role_, s.width, s.height, s.bit_depth);
      session_->start(std::max<std::size_t>(2, buffer_count));
    } catch (const std::exception& e) {
      throw DeviceError(ErrorKind::io, name(), name() + ": starting the stream failed: " + e.what());
    }
    std::lock_guard lk(m_);
    format_ = f;
    capacity_ = std::max<std::size_t>(1, buffer_count);
    queue_.clear();
    requests_queued_ = frames_completed_ = 0;
    have_last_sequence_ = false;
    period_ns_ = static_cast<std::int64_t>(1e9 / s.frame_rate_hz);
    last_sensor_ns_ = monotonic_ns();
    // A request index counts only a request the session took: it is the index of the frame that
    // completes it (the allocator may give fewer buffers than asked).
    for (std::size_t i = 0; i < std::max<std::size_t>(2, buffer_count); ++i)
      if (!queue_next_locked()) break;
    depth_ = requests_queued_;
    publish_lens_latency_locked();
    streaming_ = true;
    pump_ = std::thread([this] { pump(); });
  }
  void stop() override {
    streaming_ = false;
    if (pump_.joinable()) pump_.join();
    {
      std::lock_guard ll(lens_->m);
      lens_->latency_ns = 0;  // no request in flight: a move shows in the next stream's first frames
    }
    try {
      session_->stop();
    } catch (const std::exception&) {
    }
  }
  bool streaming() const override { return streaming_; }
  void software_trigger() override {
    throw DeviceError(ErrorKind::unsupported, name(),
                      name() + ": libcamera cameras have no software trigger");
  }
  std::optional<Frame> wait_frame(std::chrono::milliseconds timeout) override {
    std::unique_lock lk(m_);
    const bool ready = frame_cv_.wait_for(lk, timeout, [&] { return !queue_.empty() || lost_; });
    if (lost_) throw DeviceError(ErrorKind::lost, name(), name() + ": the camera disconnected");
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
  static int latency_cfg(const nlohmann::json& cfg, const char* key, int fallback) {
    const auto l = cfg.value("control_latency_frames", nlohmann::json::object());
    return l.value(key, fallback);
  }
  [[noreturn]] void bad(const std::string& field, const std::string& msg) const {
    throw DeviceError(ErrorKind::invalid_setting, name(), field + ": " + msg, field);
  }

  // Controls for request index k. Exposure and gain follow the settings; the lens is set to where
  // the ramp will be in the middle of the exposure of the frame that shows it (k + L_lens),
  // counted on the sensor clock from the last completed frame (before the first, from the
  // stream's start): the VCM holds one position per frame.
  RequestControls controls_for_locked(std::uint64_t k) {
    RequestControls c;
    c.exposure_us = static_cast<std::int32_t>(std::lround(settings_.exposure_us));
    c.analogue_gain = static_cast<float>(std::pow(10.0, settings_.gain_db / 20.0));
    c.frame_duration_us = static_cast<std::int64_t>(std::llround(1e6 / settings_.frame_rate_hz));
    std::lock_guard ll(lens_->m);
    if (lens_->present) {
      const std::uint64_t last = frames_completed_ > 0 ? frames_completed_ - 1 : 0;
      const auto ahead =
          static_cast<std::int64_t>(k + static_cast<std::uint64_t>(lens_latency_.latency_frames())) -
          static_cast<std::int64_t>(last);
      const std::int64_t t = last_sensor_ns_ + ahead * period_ns_ + std::int64_t{*c.exposure_us} * 500;
      c.lens_dioptre = static_cast<float>(lens_->at(t));
    }
    return c;
  }

  // From a move command to the first frame that can follow it: the requests in flight (at most
  // the pipeline's depth) carry their positions already, and the next one shows L_lens frames
  // after its own frame. Counted in periods of the asked frame rate, so the latency a sweep leads
  // by is the one its move then gets (a measured period would change in between).
  void publish_lens_latency_locked() {
    const auto period = static_cast<std::int64_t>(std::llround(1e9 / settings_.frame_rate_hz));
    std::lock_guard ll(lens_->m);
    lens_->latency_ns = (static_cast<std::int64_t>(depth_) + 1 + lens_latency_.latency_frames()) * period;
  }

  // Queues the next request; its index is taken only when the session accepted it.
  bool queue_next_locked() {
    const RequestControls c = controls_for_locked(requests_queued_);
    if (!session_->queue(c)) return false;
    exposure_latency_.requested(requests_queued_, *c.exposure_us);
    gain_latency_.requested(requests_queued_, *c.analogue_gain);
    if (c.lens_dioptre) lens_latency_.requested(requests_queued_, *c.lens_dioptre);
    ++requests_queued_;
    return true;
  }

  void pump() {
    while (streaming_) {
      if (session_->disconnected()) {
        std::lock_guard lk(m_);
        lost_ = true;
        streaming_ = false;
        frame_cv_.notify_all();
        return;
      }
      std::optional<CompletedFrame> c;
      try {
        c = session_->wait(std::chrono::milliseconds(50));
      } catch (const std::exception&) {
        std::lock_guard lk(m_);
        lost_ = true;
        streaming_ = false;
        frame_cv_.notify_all();
        return;
      }
      if (!c) continue;
      std::lock_guard lk(m_);
      const std::uint64_t k = frames_completed_++;
      if (have_last_sequence_ && c->sequence > last_sequence_ + 1)
        counters_.dropped += c->sequence - last_sequence_ - 1;
      if (have_last_sequence_ && c->sequence > last_sequence_ && c->sensor_timestamp_ns > last_sensor_ns_) {
        // Frame period from the sensor clock, smoothed: the lens prediction needs it. A step of
        // over 5 % is a new frame duration taking effect (a stream's first frames still run at
        // the previous one, the control applied L frames late), taken at once.
        const std::int64_t dt = (c->sensor_timestamp_ns - last_sensor_ns_) /
                                static_cast<std::int64_t>(c->sequence - last_sequence_);
        period_ns_ = std::abs(dt - period_ns_) * 20 > period_ns_ ? dt : (3 * period_ns_ + dt) / 4;
      }
      have_last_sequence_ = true;
      last_sequence_ = c->sequence;
      if (c->sensor_timestamp_ns > 0) last_sensor_ns_ = c->sensor_timestamp_ns;
      if (c->exposure_us) exposure_latency_.observed(k, *c->exposure_us);
      if (c->analogue_gain) gain_latency_.observed(k, *c->analogue_gain);
      if (c->lens_dioptre) {
        lens_latency_.observed(k, *c->lens_dioptre);
        std::lock_guard ll(lens_->m);
        // The lens held that position for the whole exposure: a sample at its middle.
        lens_->measured = *c->lens_dioptre;
        lens_->measured_ns =
            c->sensor_timestamp_ns +
            static_cast<std::int64_t>(c->exposure_us ? *c->exposure_us : settings_.exposure_us) * 500;
        lens_->history.emplace_back(lens_->measured, lens_->measured_ns);
        if (lens_->history.size() > 256) lens_->history.pop_front();
      }
      queue_next_locked();
      publish_lens_latency_locked();
      if (!c->ok) {
        ++failed_;
        ++counters_.dropped;
        continue;
      }
      if (queue_.size() >= capacity_) {
        ++counters_.underruns;
        ++counters_.dropped;
        continue;
      }
      Frame f;
      f.image = std::move(c->image);
      f.frame_id = c->sequence;
      f.sensor_timestamp_ns = c->sensor_timestamp_ns;
      f.host_monotonic_ns = c->host_monotonic_ns;
      f.host_realtime_ns = realtime_ns() - (monotonic_ns() - c->host_monotonic_ns);
      // What the sensor did, not what was asked (they differ for L frames after a change).
      f.exposure_us = c->exposure_us ? *c->exposure_us : settings_.exposure_us;
      f.gain_db = c->analogue_gain ? 20 * std::log10(std::max(1e-6f, *c->analogue_gain)) : settings_.gain_db;
      queue_.push_back(std::move(f));
      ++counters_.delivered;
      frame_cv_.notify_all();
    }
  }

  std::unique_ptr<CameraSession> session_;
  std::shared_ptr<LensChannel> lens_;
  std::string id_, role_;
  mutable std::mutex m_;
  std::condition_variable frame_cv_;
  SensorInfo info_;
  StreamFormat format_;
  CameraLimits limits_;
  CameraSettings settings_;
  CameraCounters counters_;
  ControlLatencyTracker exposure_latency_, gain_latency_, lens_latency_;
  std::deque<Frame> queue_;
  std::size_t capacity_ = 4;
  std::thread pump_;
  std::atomic<bool> streaming_{false};
  bool connected_ = false, lost_ = false, have_settings_ = false, have_last_sequence_ = false;
  std::uint64_t requests_queued_ = 0, frames_completed_ = 0, failed_ = 0;
  std::uint64_t depth_ = 0;  // requests the session took at the stream's start
  std::uint32_t last_sequence_ = 0;
  std::int64_t period_ns_ = 33'333'333, last_sensor_ns_ = 0;
};

// The VCM seen as a focus actuator: position_mm = dioptres × mm_per_dioptre.
class LibcameraLens final : public FocusActuator {
 public:
  LibcameraLens(const std::string& name, const nlohmann::json& cfg, std::shared_ptr<LensChannel> lens)
      : FocusActuator(name), lens_(std::move(lens)) {
    mm_per_dioptre_ = cfg.value("mm_per_dioptre", 1.0);
    max_speed_dioptre_s_ = cfg.value("max_speed_dioptre_s", 50.0);
    cfg_min_ = cfg.value("min_dioptre", -1.0);
    cfg_max_ = cfg.value("max_dioptre", -1.0);
    if (!(mm_per_dioptre_ > 0))
      throw DeviceError(ErrorKind::invalid_setting, name, "devices." + name + ".mm_per_dioptre: expected > 0",
                        "mm_per_dioptre");
  }
  std::string backend() const override { return "libcamera"; }
  nlohmann::json describe() const override {
    const ActuatorLimits l = limits();
    std::lock_guard lk(lens_->m);
    return {{"backend", "libcamera"},
            {"model", "camera VCM (LensPosition)"},
            {"kind", kind()},
            {"capabilities", {"move_to", "readback_from_metadata", "stop", "park", "per_frame_ramp"}},
            {"limits",
             {{"min_mm", l.min_mm},
              {"max_mm", l.max_mm},
              {"max_speed_mm_s", l.max_speed_mm_s},
              {"park_mm", l.park_mm},
              {"mm_per_dioptre", mm_per_dioptre_}}},
            {"counters", {{"moves", lens_->moves}}},
            {"connected", lens_->present && lens_->camera_connected}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(lens_->m);
    return {{"target_mm", lens_->p1 * mm_per_dioptre_}, {"speed_mm_s", lens_->speed * mm_per_dioptre_}};
  }
  void set(const nlohmann::json& s) override {
    if (!s.is_object())
      throw DeviceError(ErrorKind::invalid_setting, name(), "settings: expected an object", "settings");
    for (const auto& [k, v] : s.items())
      if ((k != "target_mm" && k != "speed_mm_s") || !v.is_number())
        throw DeviceError(ErrorKind::invalid_setting, name(),
                          k + ": unknown or not a number (known: target_mm, speed_mm_s)", k);
    if (!s.contains("target_mm"))
      throw DeviceError(ErrorKind::invalid_setting, name(), "target_mm: expected a number", "target_mm");
    move_to(s["target_mm"], s.value("speed_mm_s", limits().max_speed_mm_s));
  }
  void connect() override {
    if (!connected())
      throw DeviceError(ErrorKind::not_connected, name(), name() + ": connect the camera first");
  }
  void disconnect() override {}
  bool connected() const override {
    std::lock_guard lk(lens_->m);
    return lens_->present && lens_->camera_connected;
  }
  ActuatorLimits limits() const override {
    std::lock_guard lk(lens_->m);
    ActuatorLimits l;
    l.min_mm = (cfg_min_ >= 0 ? cfg_min_ : lens_->min_d) * mm_per_dioptre_;
    l.max_mm = (cfg_max_ >= 0 ? cfg_max_ : lens_->max_d) * mm_per_dioptre_;
    l.max_speed_mm_s = max_speed_dioptre_s_ * mm_per_dioptre_;
    l.max_accel_mm_s2 = 1e9;  // a VCM step per frame: no ramp-up of its own
    l.latency_ms = static_cast<double>(lens_->latency_ns) * 1e-6;
    l.park_mm = l.min_mm;
    return l;
  }
  void move_to(double target_mm, double speed_mm_s) override {
    const ActuatorLimits l = limits();
    if (!(target_mm >= l.min_mm - 1e-9 && target_mm <= l.max_mm + 1e-9))
      throw DeviceError(ErrorKind::invalid_setting, name(), "target outside the lens travel", "target_mm");
    if (!(speed_mm_s > 0 && speed_mm_s <= l.max_speed_mm_s * (1 + 1e-9)))
      throw DeviceError(ErrorKind::invalid_setting, name(), "speed outside (0, max]", "speed_mm_s");
    std::lock_guard lk(lens_->m);
    if (!lens_->present || !lens_->camera_connected)
      throw DeviceError(ErrorKind::not_connected, name(),
                        name() + ": the camera is not connected or has no lens");
    const std::int64_t now = monotonic_ns();
    lens_->p0 = lens_->at(now);
    lens_->p1 = target_mm / mm_per_dioptre_;
    lens_->speed = speed_mm_s / mm_per_dioptre_;
    lens_->t0_ns = now + lens_->latency_ns;  // the requests in flight keep their positions
    ++lens_->moves;
  }
  void wait_idle(std::chrono::milliseconds timeout) override {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (moving()) {
      if (std::chrono::steady_clock::now() >= deadline)
        throw DeviceError(ErrorKind::timeout, name(), name() + ": lens move did not finish in time");
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
  }
  // The position the last frame's metadata reported (LensPosition), at that frame's timestamp.
  PositionSample position() override {
    std::lock_guard lk(lens_->m);
    if (!lens_->camera_connected)
      throw DeviceError(ErrorKind::lost, name(), name() + ": the camera disconnected");
    return {lens_->measured * mm_per_dioptre_, lens_->measured_ns, monotonic_ns() < lens_->end_ns()};
  }
  bool readings_come_with_frames() const override { return true; }
  // Every frame's reading after since_ns (the frames' metadata, kept for the last 256 frames).
  std::vector<PositionSample> readings_since(std::int64_t since_ns) override {
    std::lock_guard lk(lens_->m);
    if (!lens_->camera_connected)
      throw DeviceError(ErrorKind::lost, name(), name() + ": the camera disconnected");
    std::vector<PositionSample> out;
    const bool moving = monotonic_ns() < lens_->end_ns();
    for (const auto& [dioptre, t] : lens_->history)
      if (t > since_ns) out.push_back({dioptre * mm_per_dioptre_, t, moving});
    return out;
  }
  bool moving() override {
    std::lock_guard lk(lens_->m);
    return monotonic_ns() < lens_->end_ns();
  }
  void stop() override {
    std::lock_guard lk(lens_->m);
    const std::int64_t now = monotonic_ns();
    lens_->p0 = lens_->p1 = lens_->at(now);
    lens_->t0_ns = now;
  }
  void park() override {
    move_to(limits().park_mm, limits().max_speed_mm_s);
    wait_idle(std::chrono::milliseconds(2000));
  }

 private:
  std::shared_ptr<LensChannel> lens_;
  double mm_per_dioptre_ = 1, max_speed_dioptre_s_ = 50, cfg_min_ = -1, cfg_max_ = -1;
};

}  // namespace

std::unique_ptr<Camera> make_libcamera_camera(const std::string& name, const nlohmann::json& cfg,
                                              std::unique_ptr<CameraSession> session) {
  auto cam = std::make_unique<LibcameraCamera>(name, cfg, std::move(session));
  try {
    cam->connect();
  } catch (const DeviceError&) {
  }
  return cam;
}

std::unique_ptr<Camera> make_libcamera_camera(const std::string& name, const nlohmann::json& cfg) {
  return make_libcamera_camera(name, cfg, make_libcamera_session());
}

std::unique_ptr<FocusActuator> make_libcamera_lens(const std::string& name, const nlohmann::json& cfg) {
  const std::string id = cfg.value("camera_id", std::string());
  std::shared_ptr<LensChannel> lens;
  {
    std::lock_guard lk(g_lens_m);
    const auto it = g_lenses.find(id);
    if (it != g_lenses.end()) lens = it->second.lock();
  }
  if (!lens)
    throw DeviceError(ErrorKind::invalid_setting, name,
                      "devices." + name + ".camera_id: no libcamera camera '" + id + "' in this rig",
                      "camera_id");
  return std::make_unique<LibcameraLens>(name, cfg, std::move(lens));
}

}  // namespace psfcam::drivers::libcamera_backend
