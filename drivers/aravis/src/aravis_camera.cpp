// Aravis camera: opens a GigE Vision / USB3 Vision camera by id, serial or address, maps
// CameraSettings onto the standard SFNC features (through ArvCamera, which knows the vendor
// variants: ExposureTime/ExposureTimeAbs, Gain/GainRaw, AcquisitionFrameRate...), streams into
// buffers allocated at start(), and reports the stream's own counters.
//
// Loss of the camera is detected two ways: Aravis' heartbeat thread emits "control-lost", and
// wait_frame probes the control channel itself when no frame has come for control_probe_ms (the
// heartbeat alone can take several seconds to notice). Both end in DeviceError(lost); connect()
// opens the camera again and re-applies the last settings.
#include "psfcam/drivers/aravis/aravis_camera.hpp"

#include <arv.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <mutex>

namespace psfcam::drivers::aravis {
namespace {

// Owns a GError and frees it.
class GErrorBox {
 public:
  GErrorBox() = default;
  GErrorBox(const GErrorBox&) = delete;
  GErrorBox& operator=(const GErrorBox&) = delete;
  ~GErrorBox() { clear(); }
  GError** out() {
    clear();
    return &e_;
  }
  explicit operator bool() const { return e_ != nullptr; }
  const GError* get() const { return e_; }
  std::string message() const { return e_ ? e_->message : ""; }
  void clear() {
    if (e_) g_error_free(e_);
    e_ = nullptr;
  }

 private:
  GError* e_ = nullptr;
};

// A failed control transfer means the link is gone; a genicam-level refusal is a bad setting.
ErrorKind kind_of(const GError* e) {
  if (e->domain == ARV_DEVICE_ERROR) {
    switch (e->code) {
      case ARV_DEVICE_ERROR_TIMEOUT:
      case ARV_DEVICE_ERROR_TRANSFER_ERROR:
      case ARV_DEVICE_ERROR_NOT_CONNECTED:
      case ARV_DEVICE_ERROR_NOT_FOUND:
        return ErrorKind::lost;
      case ARV_DEVICE_ERROR_NOT_CONTROLLER:
      case ARV_DEVICE_ERROR_PROTOCOL_ERROR_BUSY:
        return ErrorKind::busy;
      case ARV_DEVICE_ERROR_FEATURE_NOT_FOUND:
      case ARV_DEVICE_ERROR_PROTOCOL_ERROR_NOT_IMPLEMENTED:
        return ErrorKind::unsupported;
      default:
        return ErrorKind::io;
    }
  }
  return ErrorKind::io;
}

std::string pixel_format_name(ArvPixelFormat f) {
  switch (f) {
    case ARV_PIXEL_FORMAT_MONO_8:
      return "Mono8";
    case ARV_PIXEL_FORMAT_MONO_10:
      return "Mono10";
    case ARV_PIXEL_FORMAT_MONO_12:
      return "Mono12";
    case ARV_PIXEL_FORMAT_MONO_12_PACKED:
      return "Mono12Packed";
    case ARV_PIXEL_FORMAT_MONO_16:
      return "Mono16";
    default:
      return "unknown";
  }
}

int bit_depth_of(const std::string& pixel_format) {
  if (pixel_format == "Mono8") return 8;
  if (pixel_format == "Mono10") return 10;
  if (pixel_format == "Mono12" || pixel_format == "Mono12Packed") return 12;
  if (pixel_format == "Mono16") return 16;
  return 0;
}

std::vector<std::string> take_strings(const char** list, guint n) {
  std::vector<std::string> out;
  for (guint i = 0; list && i < n; ++i) out.emplace_back(list[i]);
  g_free(list);
  return out;
}

class AravisCamera final : public Camera {
 public:
  AravisCamera(const std::string& name, AravisCameraConfig cfg) : Camera(name), cfg_(std::move(cfg)) {
    settings_.bit_depth = cfg_.bit_depth;
  }
  ~AravisCamera() override {
    std::scoped_lock lk(io_m_, m_);
    teardown_locked();
  }

  std::string backend() const override { return "aravis"; }

  nlohmann::json describe() const override {
    const CameraCounters c = counters();
    std::lock_guard lk(m_);
    const std::uint64_t resend_requests = resend_requests_ + stream_totals_locked().resend_requests;
    nlohmann::json sources = available_sources_;
    nlohmann::json formats = available_formats_;
    return {{"backend", "aravis"},
            {"model", vendor_ + " " + model_},
            {"kind", kind()},
            {"id", opened_id_},
            {"serial", serial_},
            {"address", address_},
            {"protocol", protocol_},
            {"capabilities",
             {"free_run", "software_trigger", "external_trigger", "sensor_timestamps", "frame_ids",
              "stream_statistics", "reconnect"}},
            {"limits",
             {{"max_width", limits_.max_width},
              {"max_height", limits_.max_height},
              {"min_exposure_us", limits_.min_exposure_us},
              {"max_exposure_us", limits_.max_exposure_us},
              {"max_gain_db", limits_.max_gain_db},
              {"max_frame_rate_hz", limits_.max_frame_rate_hz},
              {"bit_depth", limits_.bit_depth},
              {"pixel_formats", formats},
              {"trigger_sources", sources},
              {"gain_feature", gain_feature_}}},
            {"counters",
             {{"delivered", c.delivered},
              {"dropped", c.dropped},
              {"underruns", c.underruns},
              {"missing_packets", c.missing_packets},
              {"resent_packets", c.resent_packets},
              {"timeouts", c.timeouts},
              {"resend_requests", resend_requests},
              {"incomplete_frames", incomplete_},
              {"reconnects", reconnects_}}},
            {"pixel_format", pixel_format_},
            {"connected", connected_},
            {"streaming", streaming_.load()},
            {"last_error", last_error_}};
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
    if (!s.is_object()) invalid("settings", "expected an object");
    static const char* known[] = {"width",   "height",        "bit_depth", "exposure_us",
                                  "gain_db", "frame_rate_hz", "trigger",   "trigger_source"};
    for (const auto& [k, v] : s.items()) {
      if (std::none_of(std::begin(known), std::end(known), [&](const char* n) { return k == n; }))
        invalid(
            k,
            "unknown setting (known: width, height, bit_depth, exposure_us, gain_db, frame_rate_hz, trigger, "
            "trigger_source)");
      if (k == "trigger" || k == "trigger_source") {
        if (!v.is_string()) invalid(k, "expected a string");
      } else if (!v.is_number()) {
        invalid(k, "expected a number");
      } else if ((k == "width" || k == "height" || k == "bit_depth") &&
                 !(v.get<double>() >= 0 && v.get<double>() <= (1 << 20) &&
                   std::floor(v.get<double>()) == v.get<double>())) {
        invalid(k, "expected a whole number of at most 2^20");  // checked before the cast to int
      }
    }
    CameraSettings next = settings();
    if (s.contains("width")) next.width = s["width"].get<int>();
    if (s.contains("height")) next.height = s["height"].get<int>();
    if (s.contains("bit_depth")) next.bit_depth = s["bit_depth"].get<int>();
    if (s.contains("exposure_us")) next.exposure_us = s["exposure_us"].get<double>();
    if (s.contains("gain_db")) next.gain_db = s["gain_db"].get<double>();
    if (s.contains("frame_rate_hz")) next.frame_rate_hz = s["frame_rate_hz"].get<double>();
    if (s.contains("trigger")) {
      const auto m = trigger_mode_from_string(s["trigger"].get<std::string>());
      if (!m) invalid("trigger", "expected free_run, software or external");
      next.trigger = *m;
    }
    if (s.contains("trigger_source")) next.trigger_source = s["trigger_source"].get<std::string>();
    configure(next);
  }

  void connect() override {
    std::scoped_lock lk(io_m_);
    {
      std::lock_guard sl(m_);
      teardown_locked();
    }
    try {
      open_locked();
      read_limits_locked();
      CameraSettings s;
      bool reapply;
      {
        std::lock_guard sl(m_);
        s = settings_;
        reapply = have_settings_;
      }
      if (!reapply) s = read_settings_locked();
      validate(s);
      apply_locked(s);
      std::lock_guard sl(m_);
      settings_ = s;
      have_settings_ = true;
      connected_ = true;
      if (ever_connected_) ++reconnects_;
      ever_connected_ = true;
      last_error_.clear();
    } catch (const DeviceError& e) {
      std::lock_guard sl(m_);
      last_error_ = e.what();
      teardown_locked();
      throw;
    }
  }

  void disconnect() override {
    std::scoped_lock lk(io_m_, m_);
    teardown_locked();
  }

  bool connected() const override {
    std::lock_guard lk(m_);
    return connected_ && !control_lost_;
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
    validate(s);
    std::lock_guard lk(io_m_);
    bool live;
    CameraSettings current;
    {
      std::lock_guard sl(m_);
      live = connected_ && !control_lost_;
      current = settings_;
    }
    if (live) {
      if (streaming_ &&
          (s.width != current.width || s.height != current.height || s.bit_depth != current.bit_depth ||
           s.trigger != current.trigger || s.trigger_source != current.trigger_source))
        throw DeviceError(ErrorKind::busy, name(),
                          "geometry, bit depth and trigger can only change while the camera is stopped");
      apply_locked(s);
    }
    std::lock_guard sl(m_);
    settings_ = s;
    have_settings_ = true;
  }

  void start(std::size_t buffer_count) override {
    stop();
    std::lock_guard lk(io_m_);
    require_live();
    GErrorBox err;
    const guint payload = arv_camera_get_payload(camera_, err.out());
    if (err) fail(err, "reading PayloadSize");
    ArvStream* stream = arv_camera_create_stream(camera_, nullptr, nullptr, err.out());
    if (err || !stream) fail(err, "creating the stream channel");
    if (ARV_IS_GV_STREAM(stream))
      g_object_set(
          stream, "packet-resend",
          cfg_.packet_resend ? ARV_GV_STREAM_PACKET_RESEND_ALWAYS : ARV_GV_STREAM_PACKET_RESEND_NEVER,
          nullptr);
    const std::size_t n = std::max<std::size_t>(2, buffer_count);
    for (std::size_t i = 0; i < n; ++i) arv_stream_push_buffer(stream, arv_buffer_new_allocate(payload));
    {
      std::lock_guard sl(m_);
      stream_ = stream;
      const CameraSettings s = settings_;
      // Host-side images: one per stream buffer plus the frames the consumer may still hold.
      pool_.assign(n + 2, cv::Mat());
      for (auto& m : pool_) m.create(s.height, s.width, CV_16UC1);
      pool_next_ = 0;
      ids_.reset();
    }
    arv_camera_set_acquisition_mode(camera_, ARV_ACQUISITION_MODE_CONTINUOUS, err.out());
    if (err) fail(err, "setting AcquisitionMode=Continuous");
    arv_camera_start_acquisition(camera_, err.out());
    if (err) fail(err, "AcquisitionStart");
    last_activity_ns_ = monotonic_ns();
    streaming_ = true;
  }

  void stop() override {
    std::scoped_lock lk(io_m_, m_);
    stop_locked();
  }

  bool streaming() const override { return streaming_; }

  void software_trigger() override {
    std::lock_guard lk(io_m_);
    require_live();
    GErrorBox err;
    arv_camera_software_trigger(camera_, err.out());
    if (err) fail(err, "TriggerSoftware");
  }

  std::optional<Frame> wait_frame(std::chrono::milliseconds timeout) override {
    const std::int64_t deadline = monotonic_ns() + static_cast<std::int64_t>(timeout.count()) * 1'000'000;
    for (;;) {
      {
        std::lock_guard lk(io_m_);
        require_live();
        if (!stream_)
          throw DeviceError(ErrorKind::not_connected, name(), name() + " is not streaming (call start)");
        const std::int64_t now = monotonic_ns();
        // Pop in short slices so settings and triggers from other threads are not held up.
        const std::int64_t slice_ns = std::clamp<std::int64_t>(deadline - now, 0, 20'000'000);
        ArvBuffer* buffer = arv_stream_timeout_pop_buffer(stream_, static_cast<guint64>(slice_ns / 1000));
        if (buffer) {
          last_activity_ns_ = monotonic_ns();
          if (auto f = take_frame_locked(buffer)) return f;
          continue;
        }
        if (monotonic_ns() - last_activity_ns_ >
            static_cast<std::int64_t>(cfg_.control_probe_ms) * 1'000'000) {
          probe_link_locked();
          last_activity_ns_ = monotonic_ns();
        }
      }
      if (monotonic_ns() >= deadline) {
        std::lock_guard sl(m_);
        ++counters_.timeouts;
        return std::nullopt;
      }
    }
  }

  CameraCounters counters() const override {
    std::lock_guard lk(m_);
    CameraCounters c = counters_;
    const StreamTotals live = stream_totals_locked();
    c.underruns += live.underruns;
    c.missing_packets += live.missing_packets;
    c.resent_packets += live.resent_packets;
    return c;
  }

 private:
  struct StreamTotals {
    std::uint64_t underruns = 0, missing_packets = 0, resent_packets = 0, resend_requests = 0;
  };

  [[noreturn]] void invalid(const std::string& field, const std::string& msg) const {
    throw DeviceError(ErrorKind::invalid_setting, name(), field + ": " + msg, field);
  }

  // A GError from Aravis becomes a DeviceError; a dead link also marks the camera lost.
  [[noreturn]] void fail(const GErrorBox& err, const std::string& what, const std::string& field = {}) {
    const ErrorKind kind = err ? kind_of(err.get()) : ErrorKind::io;
    const std::string msg = name() + ": " + what + " failed" + (err ? ": " + err.message() : std::string());
    {
      std::lock_guard sl(m_);
      last_error_ = msg;
      if (kind == ErrorKind::lost) control_lost_ = true;
    }
    throw DeviceError(field.empty() ? kind : ErrorKind::invalid_setting, name(), msg, field);
  }

  void require_live() {
    std::lock_guard sl(m_);
    if (control_lost_) {
      streaming_ = false;
      throw DeviceError(
          ErrorKind::lost, name(),
          name() + " lost its control link (camera " + opened_id_ + " unplugged or powered off)");
    }
    if (!connected_ || !camera_)
      throw DeviceError(ErrorKind::not_connected, name(), name() + " is not connected");
  }

  void validate(const CameraSettings& s) const {
    CameraLimits l;
    bool known;
    {
      std::lock_guard lk(m_);
      l = limits_;
      known = limits_known_;
    }
    if (mono_pixel_format(s.bit_depth).empty()) invalid("bit_depth", "expected 8, 10, 12 or 16");
    if (s.width < 1 || (known && s.width > l.max_width))
      invalid("width", "outside [1, " + std::to_string(l.max_width) + "]");
    if (s.height < 1 || (known && s.height > l.max_height))
      invalid("height", "outside [1, " + std::to_string(l.max_height) + "]");
    if (!(s.exposure_us > 0) ||
        (known && !(s.exposure_us >= l.min_exposure_us && s.exposure_us <= l.max_exposure_us)))
      invalid("exposure_us", "outside [" + std::to_string(l.min_exposure_us) + ", " +
                                 std::to_string(l.max_exposure_us) + "] us");
    if (!(s.gain_db >= 0) || (known && s.gain_db > l.max_gain_db))
      invalid("gain_db", "outside [0, " + std::to_string(l.max_gain_db) + "]");
    if (!(s.frame_rate_hz > 0) || (known && s.frame_rate_hz > l.max_frame_rate_hz))
      invalid("frame_rate_hz", "outside (0, " + std::to_string(l.max_frame_rate_hz) + "] Hz");
    if (s.trigger == TriggerMode::free_run && s.exposure_us > 1e6 / s.frame_rate_hz)
      invalid("exposure_us", "longer than the frame period at " + std::to_string(s.frame_rate_hz) + " fps");
    if (s.trigger == TriggerMode::external) {
      std::lock_guard lk(m_);
      if (!available_sources_.empty() && std::find(available_sources_.begin(), available_sources_.end(),
                                                   s.trigger_source) == available_sources_.end())
        invalid("trigger_source", "'" + s.trigger_source + "' is not a trigger source of this camera");
    }
  }

  std::string resolve_id_locked() const {
    if (!cfg_.id.empty()) return cfg_.id;
    if (!cfg_.address.empty()) return cfg_.address;
    arv_update_device_list();
    const unsigned n = arv_get_n_devices();
    std::string seen;
    for (unsigned i = 0; i < n; ++i) {
      const char* serial = arv_get_device_serial_nbr(i);
      if (serial && cfg_.serial == serial) return arv_get_device_id(i);
      seen += std::string(seen.empty() ? "" : ", ") + (serial ? serial : "?");
    }
    throw DeviceError(ErrorKind::lost, name(),
                      name() + ": no camera with serial '" + cfg_.serial +
                          "' found (discovered: " + (seen.empty() ? "none" : seen) + ")");
  }

  void open_locked() {
    const std::string id = resolve_id_locked();
    GErrorBox err;
    ArvCamera* cam = arv_camera_new(id.c_str(), err.out());
    if (!cam || err) {
      if (cam) g_object_unref(cam);
      throw DeviceError(
          ErrorKind::lost, name(),
          name() + ": cannot open camera '" + id + "': " + (err ? err.message() : std::string("not found")));
    }
    ArvDevice* dev = arv_camera_get_device(cam);
    control_lost_ = false;
    lost_handler_ = g_signal_connect(dev, "control-lost", G_CALLBACK(&AravisCamera::on_control_lost), this);
    if (arv_camera_is_gv_device(cam)) {
      if (cfg_.packet_size > 0)
        arv_camera_gv_set_packet_size(cam, cfg_.packet_size, err.out());
      else
        arv_camera_gv_auto_packet_size(cam, err.out());
      err.clear();  // a camera that refuses test packets keeps its default size
    }
    const char* vendor = arv_camera_get_vendor_name(cam, nullptr);
    const char* model = arv_camera_get_model_name(cam, nullptr);
    const char* serial = arv_camera_get_device_serial_number(cam, nullptr);
    std::lock_guard sl(m_);
    camera_ = cam;
    opened_id_ = id;
    vendor_ = vendor ? vendor : "";
    model_ = model ? model : "";
    serial_ = serial ? serial : "";
    protocol_ =
        arv_camera_is_gv_device(cam) ? "GigEVision" : (arv_camera_is_uv_device(cam) ? "USB3Vision" : "other");
    address_ = cfg_.address;
    if (address_.empty() && arv_camera_is_gv_device(cam)) {
      GSocketAddress* a = arv_gv_device_get_device_address(ARV_GV_DEVICE(dev));
      if (a && G_IS_INET_SOCKET_ADDRESS(a)) {
        gchar* s = g_inet_address_to_string(g_inet_socket_address_get_address(G_INET_SOCKET_ADDRESS(a)));
        address_ = s;
        g_free(s);
      }
    }
  }

  static void on_control_lost(ArvDevice*, gpointer self) {
    static_cast<AravisCamera*>(self)->control_lost_ = true;
  }

  void read_limits_locked() {
    GErrorBox err;
    CameraLimits l;
    gint wmin = 0, wmax = 0, hmin = 0, hmax = 0;
    arv_camera_get_width_bounds(camera_, &wmin, &wmax, err.out());
    if (err) fail(err, "reading Width bounds");
    arv_camera_get_height_bounds(camera_, &hmin, &hmax, err.out());
    if (err) fail(err, "reading Height bounds");
    l.max_width = wmax;
    l.max_height = hmax;
    double lo = 0, hi = 0;
    arv_camera_get_exposure_time_bounds(camera_, &lo, &hi, err.out());
    if (!err) {
      l.min_exposure_us = lo;
      l.max_exposure_us = hi;
    }
    std::string gain_feature = "none";
    if (arv_camera_is_gain_available(camera_, nullptr)) {
      arv_camera_get_gain_bounds(camera_, &lo, &hi, err.out());
      if (!err) l.max_gain_db = hi;
      gain_feature = arv_device_is_feature_available(arv_camera_get_device(camera_), "Gain", nullptr)
                         ? "Gain (dB)"
                         : "GainRaw (raw)";
    } else {
      l.max_gain_db = 0;
    }
    l.max_frame_rate_hz = 1e6;
    if (arv_camera_is_frame_rate_available(camera_, nullptr)) {
      arv_camera_get_frame_rate_bounds(camera_, &lo, &hi, err.out());
      if (!err) l.max_frame_rate_hz = hi;
    }
    guint nf = 0;
    const char** format_list = arv_camera_dup_available_pixel_formats_as_strings(camera_, &nf, nullptr);
    auto formats = take_strings(format_list, nf);
    int deepest = 0;
    for (const auto& f : formats) deepest = std::max(deepest, bit_depth_of(f));
    l.bit_depth = deepest;
    guint ns = 0;
    const char** source_list = arv_camera_dup_available_trigger_sources(camera_, &ns, nullptr);
    auto sources = take_strings(source_list, ns);
    std::lock_guard sl(m_);
    limits_ = l;
    limits_known_ = true;
    available_formats_ = formats;
    available_sources_ = sources;
    gain_feature_ = gain_feature;
  }

  CameraSettings read_settings_locked() {
    CameraSettings s;
    GErrorBox err;
    gint x = 0, y = 0, w = 0, h = 0;
    arv_camera_get_region(camera_, &x, &y, &w, &h, err.out());
    if (err) fail(err, "reading the region");
    s.width = w;
    s.height = h;
    s.exposure_us = arv_camera_get_exposure_time(camera_, err.out());
    if (err) s.exposure_us = 5000;
    s.gain_db =
        arv_camera_is_gain_available(camera_, nullptr) ? arv_camera_get_gain(camera_, err.out()) : 0.0;
    if (err) s.gain_db = 0;
    s.frame_rate_hz = arv_camera_is_frame_rate_available(camera_, nullptr)
                          ? arv_camera_get_frame_rate(camera_, err.out())
                          : 30.0;
    if (err || !(s.frame_rate_hz > 0)) s.frame_rate_hz = 30.0;
    s.trigger = TriggerMode::free_run;
    s.trigger_source = "Software";
    const char* current = arv_camera_get_pixel_format_as_string(camera_, nullptr);
    if (cfg_.bit_depth_given)
      s.bit_depth = cfg_.bit_depth;
    else if (current && bit_depth_of(current) > 0)
      s.bit_depth = bit_depth_of(current);
    else
      s.bit_depth = limits().bit_depth > 0 ? limits().bit_depth : 8;
    return s;
  }

  // Order matters: Aravis' frame-rate setter turns FrameStart triggering off on several vendors,
  // so the trigger is configured after it; exposure after the trigger (some cameras bound the
  // exposure by the frame period).
  void apply_locked(const CameraSettings& s) {
    GErrorBox err;
    std::string format = mono_pixel_format(s.bit_depth);
    {
      std::lock_guard sl(m_);
      auto offered = [&](const std::string& f) {
        return std::find(available_formats_.begin(), available_formats_.end(), f) != available_formats_.end();
      };
      // 12 significant bits travel packed on cameras that have no unpacked Mono12.
      if (format == "Mono12" && !offered(format) && offered("Mono12Packed")) format = "Mono12Packed";
      if (!available_formats_.empty() && std::find(available_formats_.begin(), available_formats_.end(),
                                                   format) == available_formats_.end()) {
        std::string list;
        for (const auto& f : available_formats_) list += (list.empty() ? "" : ", ") + f;
        invalid("bit_depth", "this camera has no " + format + " (pixel formats: " + list + ")");
      }
    }
    if (!streaming_) {
      gint x = 0, y = 0, w = 0, h = 0;
      arv_camera_get_region(camera_, &x, &y, &w, &h, err.out());
      if (err) fail(err, "reading the region");
      if (w != s.width || h != s.height) {
        arv_camera_set_region(camera_, 0, 0, s.width, s.height, err.out());
        if (err)
          fail(err, "setting the region " + std::to_string(s.width) + "x" + std::to_string(s.height),
               "width");
      }
      arv_camera_set_pixel_format_from_string(camera_, format.c_str(), err.out());
      if (err) fail(err, "setting PixelFormat=" + format, "bit_depth");
      if (arv_camera_is_frame_rate_available(camera_, nullptr)) {
        arv_camera_set_frame_rate(camera_, s.frame_rate_hz, err.out());
        if (err) fail(err, "setting the frame rate", "frame_rate_hz");
      }
      switch (s.trigger) {
        case TriggerMode::free_run:
          arv_camera_clear_triggers(camera_, err.out());
          break;
        case TriggerMode::software:
          arv_camera_set_trigger(camera_, "Software", err.out());
          break;
        case TriggerMode::external:
          arv_camera_set_trigger(camera_, s.trigger_source.c_str(), err.out());
          break;
      }
      if (err) fail(err, std::string("setting the trigger to ") + to_string(s.trigger), "trigger");
    }
    arv_camera_set_exposure_time(camera_, s.exposure_us, err.out());
    if (err) fail(err, "setting the exposure time", "exposure_us");
    if (arv_camera_is_gain_available(camera_, nullptr)) {
      arv_camera_set_gain(camera_, s.gain_db, err.out());
      if (err) fail(err, "setting the gain", "gain_db");
    }
    std::lock_guard sl(m_);
    pixel_format_ = format;
  }

  // Reads a GVCP/U3V register that never changes; failure means the control link is gone.
  void probe_link_locked() {
    GErrorBox err;
    arv_camera_get_payload(camera_, err.out());
    if (err && kind_of(err.get()) == ErrorKind::lost) {
      std::lock_guard sl(m_);
      control_lost_ = true;
      last_error_ = name() + ": control link probe failed: " + err.message();
    }
    if (control_lost_) require_live();
  }

  std::optional<Frame> take_frame_locked(ArvBuffer* buffer) {
    const ArvBufferStatus status = arv_buffer_get_status(buffer);
    std::lock_guard sl(m_);
    const FrameIdTracker::Step step = ids_.observe(arv_buffer_get_frame_id(buffer));
    counters_.dropped += step.missed;
    if (status != ARV_BUFFER_STATUS_SUCCESS) {
      ++counters_.dropped;
      ++incomplete_;
      if (status == ARV_BUFFER_STATUS_TIMEOUT) ++counters_.timeouts;
      arv_stream_push_buffer(stream_, buffer);
      return std::nullopt;
    }
    Frame f;
    // Reuse a host image nobody holds any more; allocate only when the consumer keeps them all.
    cv::Mat* target = nullptr;
    for (std::size_t i = 0; i < pool_.size() && !target; ++i) {
      cv::Mat& m = pool_[(pool_next_ + i) % pool_.size()];
      if (m.u && m.u->refcount == 1) {
        target = &m;
        pool_next_ = (pool_next_ + i + 1) % pool_.size();
      }
    }
    size_t size = 0;
    const auto* data = static_cast<const std::uint8_t*>(arv_buffer_get_image_data(buffer, &size));
    const int w = arv_buffer_get_image_width(buffer), h = arv_buffer_get_image_height(buffer);
    const std::string format = pixel_format_name(arv_buffer_get_image_pixel_format(buffer));
    try {
      cv::Mat fresh;
      unpack_mono(data, size, format, w, h, target ? *target : fresh);
      f.image = target ? *target : fresh;
    } catch (const std::invalid_argument& e) {
      arv_stream_push_buffer(stream_, buffer);
      ++counters_.dropped;
      last_error_ = e.what();
      throw DeviceError(ErrorKind::io, name(), name() + ": " + e.what());
    }
    f.frame_id = step.frame_id;
    f.sensor_timestamp_ns = static_cast<std::int64_t>(arv_buffer_get_timestamp(buffer));
    f.host_realtime_ns = static_cast<std::int64_t>(arv_buffer_get_system_timestamp(buffer));
    f.host_monotonic_ns = realtime_to_monotonic_ns(f.host_realtime_ns, realtime_ns(), monotonic_ns());
    f.exposure_us = settings_.exposure_us;
    f.gain_db = settings_.gain_db;
    arv_stream_push_buffer(stream_, buffer);
    ++counters_.delivered;
    return f;
  }

  StreamTotals stream_totals_locked() const {
    StreamTotals t;
    if (!stream_) return t;
    const guint n = arv_stream_get_n_infos(stream_);
    for (guint i = 0; i < n; ++i) {
      const std::string info = arv_stream_get_info_name(stream_, i);
      if (arv_stream_get_info_type(stream_, i) != G_TYPE_UINT64) continue;
      if (info == "n_underruns")
        t.underruns = arv_stream_get_info_uint64(stream_, i);
      else if (info == "n_missing_packets")
        t.missing_packets = arv_stream_get_info_uint64(stream_, i);
      else if (info == "n_resent_packets")
        t.resent_packets = arv_stream_get_info_uint64(stream_, i);
      else if (info == "n_resend_requests")
        t.resend_requests = arv_stream_get_info_uint64(stream_, i);
    }
    return t;
  }

  void stop_locked() {
    if (camera_ && streaming_ && !control_lost_) arv_camera_stop_acquisition(camera_, nullptr);
    if (stream_) {
      const StreamTotals t = stream_totals_locked();
      counters_.underruns += t.underruns;
      counters_.missing_packets += t.missing_packets;
      counters_.resent_packets += t.resent_packets;
      resend_requests_ += t.resend_requests;
      g_object_unref(stream_);
      stream_ = nullptr;
    }
    streaming_ = false;
  }

  void teardown_locked() {
    stop_locked();
    if (camera_) {
      ArvDevice* dev = arv_camera_get_device(camera_);
      if (lost_handler_) g_signal_handler_disconnect(dev, lost_handler_);
      lost_handler_ = 0;
      g_object_unref(camera_);
      camera_ = nullptr;
    }
    connected_ = false;
  }

  const AravisCameraConfig cfg_;
  // io_m_ serialises Aravis calls; m_ guards the state describe()/counters() read. Order: io_m_, m_.
  std::mutex io_m_;
  mutable std::mutex m_;
  ArvCamera* camera_ = nullptr;
  ArvStream* stream_ = nullptr;
  gulong lost_handler_ = 0;
  std::atomic<bool> control_lost_{false};
  std::atomic<bool> streaming_{false};
  bool connected_ = false, ever_connected_ = false, have_settings_ = false, limits_known_ = false;
  CameraLimits limits_;
  CameraSettings settings_;
  CameraCounters counters_;
  std::uint64_t incomplete_ = 0, reconnects_ = 0, resend_requests_ = 0;
  FrameIdTracker ids_;
  std::vector<cv::Mat> pool_;
  std::size_t pool_next_ = 0;
  std::int64_t last_activity_ns_ = 0;
  std::vector<std::string> available_formats_, available_sources_;
  std::string opened_id_, vendor_, model_, serial_, address_, protocol_, pixel_format_, gain_feature_,
      last_error_;
};

}  // namespace

std::unique_ptr<Camera> make_aravis_camera(const std::string& name, const nlohmann::json& cfg) {
  auto cam = std::make_unique<AravisCamera>(name, parse_aravis_config(name, cfg));
  // Like every backend, a camera that is present is connected when the rig is built; one that is
  // absent is reported by describe() and connected later (the daemon's reconnect loop).
  try {
    cam->connect();
  } catch (const DeviceError&) {
  }
  return cam;
}

}  // namespace psfcam::drivers::aravis
