#include "sim_libcamera_session.hpp"

#if defined(PSFCAM_HAVE_LIBCAMERA)
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <set>
#include <stdexcept>
#include <thread>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {
namespace lcb = libcamera_backend;

namespace {

bool packed_format(const std::string& f) { return f.size() > 6 && f.substr(f.size() - 6) == "_CSI2P"; }

// Bytes of one line of `width` pixels in `format`, before alignment.
std::size_t line_bytes(const std::string& format, int width) {
  const int bits = lcb::bit_depth_of_format(format);
  const auto w = static_cast<std::size_t>(width);
  if (bits == 8) return w;
  if (!packed_format(format)) return w * 2;
  if (bits == 10) return (w + 3) / 4 * 5;
  if (bits == 12) return (w + 1) / 2 * 3;
  throw std::invalid_argument("sim_sensor: CSI-2 packing of " + std::to_string(bits) +
                              " bits is not supported");
}

// One CSI-2 packed line: groups of 4 (10-bit) or 2 (12-bit) pixels' MSBs followed by their LSBs.
void pack_line(const std::uint16_t* src, int width, int bits, std::uint8_t* dst) {
  const int group = bits == 10 ? 4 : 2, lsb = bits - 8;
  for (int x0 = 0; x0 < width; x0 += group) {
    std::uint8_t* g = dst + (x0 / group) * (group + 1);
    for (int i = 0; i < group; ++i) {
      const int v = x0 + i < width ? src[x0 + i] & ((1 << bits) - 1) : 0;
      g[i] = static_cast<std::uint8_t>(v >> lsb);
      g[group] = static_cast<std::uint8_t>(g[group] | ((v & ((1 << lsb) - 1)) << (lsb * i)));
    }
  }
}

// The applied state of the sensor: what its registers hold (kept between streams).
struct SensorState {
  std::int32_t exposure_us = 10'000;
  float gain = 1;
  float lens_dioptre = 0;
  std::int64_t frame_duration_us = 33'333;
};

class SimLibcameraSession final : public lcb::CameraSession {
 public:
  SimLibcameraSession(const std::string& name, const nlohmann::json& cfg, double mm_per_dioptre,
                      std::shared_ptr<mock::World> world)
      : world_(std::move(world)), mm_per_dioptre_(mm_per_dioptre) {
    id_ = cfg.value("id", std::string("sim-camera"));
    if (id_.empty()) id_ = "sim-camera";
    const nlohmann::json s = cfg.value("sim_sensor", nlohmann::json::object());
    if (!s.is_object())
      throw DeviceError(ErrorKind::invalid_setting, name,
                        "devices." + name + ".sim_sensor: expected an object",
                        "devices." + name + ".sim_sensor");
    info_.id = id_;
    info_.model = s.value("model", std::string("simulated sensor (libcamera pipeline, rig simulator)"));
    info_.max_width = s.value("width", 1280);
    info_.max_height = s.value("height", 1024);
    info_.min_exposure_us = s.value("min_exposure_us", 20);
    info_.max_exposure_us = s.value("max_exposure_us", 200'000);
    info_.min_gain = 1;
    info_.max_gain = s.value("max_gain", 16.0f);
    info_.max_frame_rate_hz = s.value("max_frame_rate_hz", 120.0);
    info_.has_lens = s.value("lens", true);
    info_.min_dioptre = s.value("min_dioptre", 0.0f);
    info_.max_dioptre = s.value("max_dioptre", 10.0f);
    info_.pixel_formats =
        s.value("pixel_formats", std::vector<std::string>{"SRGGB10_CSI2P", "SRGGB12_CSI2P"});
    for (const auto& f : info_.pixel_formats) {
      line_bytes(f, 2);  // refuses a packing the pipeline cannot have
      info_.bit_depth = std::max(info_.bit_depth, lcb::bit_depth_of_format(f));
    }
    buffers_ = std::max(1, s.value("buffers", 4));
    readout_ns_ = static_cast<std::int64_t>(s.value("readout_ms", 1.0) * 1e6);
    const nlohmann::json l = s.value("control_latency_frames", nlohmann::json::object());
    exposure_latency_ = std::max(0, l.value("exposure", 2));
    gain_latency_ = std::max(0, l.value("gain", 1));
    lens_latency_ = std::max(0, l.value("lens", 1));
    const nlohmann::json faults = s.value("faults", nlohmann::json::object());
    for (const auto& q : faults.value("drop_sequences", nlohmann::json::array()))
      drop_sequences_.insert(q.get<std::uint32_t>());
  }
  ~SimLibcameraSession() override { close(); }

  lcb::SensorInfo open(const std::string& id) override {
    if (!id.empty() && id != id_) throw std::runtime_error("no camera '" + id + "' (found: " + id_ + ")");
    std::lock_guard lk(m_);
    open_ = true;
    return info_;
  }
  void close() override {
    stop();
    std::lock_guard lk(m_);
    open_ = false;
  }

  // The deepest listed format not above bit_depth, unpacked before packed (as the real session
  // chooses); lines aligned to 32 bytes as pipelines align them.
  lcb::StreamFormat configure(const std::string&, int width, int height, int bit_depth) override {
    std::lock_guard lk(m_);
    if (!open_) throw std::runtime_error("camera not open");
    if (width < 1 || width > info_.max_width || height < 1 || height > info_.max_height)
      throw std::runtime_error("size " + std::to_string(width) + "x" + std::to_string(height) +
                               " outside the sensor's");
    std::string best;
    int best_bits = 0;
    for (const auto& f : info_.pixel_formats) {
      const int bits = lcb::bit_depth_of_format(f);
      if (bits == 0 || bits > bit_depth) continue;
      if (bits > best_bits || (bits == best_bits && !packed_format(f))) {
        best = f;
        best_bits = bits;
      }
    }
    if (best.empty())
      throw std::runtime_error("no raw or mono pixel format of ≤ " + std::to_string(bit_depth) + " bits");
    format_ = {width, height, static_cast<int>((line_bytes(best, width) + 31) / 32 * 32), best};
    return format_;
  }

  void start(std::size_t buffers) override {
    stop();
    {
      std::lock_guard lk(m_);
      if (!open_ || format_.width == 0) throw std::runtime_error("configure first");
      // The allocator gives the stream at most its own count of buffers, whatever was asked.
      free_buffers_ = std::min<std::size_t>(buffers, static_cast<std::size_t>(buffers_));
      queued_.clear();
      done_.clear();
      history_.clear();
      started_ = true;
    }
    // One picture rendered before the stream starts: the simulator builds its scene on its first
    // render, which would otherwise hold up the sensor's clock for the stream's first frames (a
    // loaded machine then saw one strobe edge where camera_master waits for three).
    SensorState warm;
    {
      std::lock_guard lk(m_);
      warm = state_;
    }
    render(warm, monotonic_ns(), 0);
    running_ = true;
    sensor_ = std::thread([this] { run(); });
  }
  void stop() override {
    running_ = false;
    if (sensor_.joinable()) sensor_.join();
    std::lock_guard lk(m_);
    started_ = false;
    queued_.clear();  // cancelled: a real pipeline completes them as cancelled, never as frames
    done_.clear();
    free_buffers_ = 0;
  }

  bool queue(const lcb::RequestControls& c) override {
    std::lock_guard lk(m_);
    if (!started_ || free_buffers_ == 0) return false;
    --free_buffers_;
    queued_.push_back(c);
    return true;
  }
  std::optional<lcb::CompletedFrame> wait(std::chrono::milliseconds timeout) override {
    std::unique_lock lk(m_);
    if (!cv_.wait_for(lk, timeout, [&] { return !done_.empty(); })) return std::nullopt;
    lcb::CompletedFrame f = std::move(done_.front());
    done_.pop_front();
    return f;
  }
  bool disconnected() const override { return false; }

 private:
  // One exposure of the sensor: the request it completes (none: lost before a buffer) and the
  // sensor's state during it.
  struct Exposure {
    bool has_request = false;
    SensorState state;
  };

  // The sensor's frame clock: each pass exposes one frame at its clock tick, raises the strobe,
  // and completes the frame's request after exposure and readout.
  void run() {
    // The sensor's first exposure starts a frame after the stream does (its start-up), as on a
    // board: the driver has queued its first requests by then.
    std::int64_t t0 = monotonic_ns() + frame_ns();
    for (std::uint32_t sequence = 0; running_; ++sequence) {
      sleep_until(t0);
      const Exposure e = expose(sequence);
      if (world_) world_->camera_exposed(t0);
      const std::int64_t exposure_ns = std::int64_t{e.state.exposure_us} * 1000;
      if (e.has_request) {
        const std::int64_t ready_at = t0 + exposure_ns + readout_ns_;
        sleep_until(ready_at);
        complete(render(e.state, t0, sequence), e.state, sequence, t0, ready_at);
      }
      // A frame lasts its FrameDurationLimits, and at least its exposure and readout.
      t0 += std::max(e.state.frame_duration_us * 1000, exposure_ns + readout_ns_);
    }
  }

  // Takes the oldest queued request for the exposure with this sequence number, and applies the
  // controls of the request L before it (per control).
  Exposure expose(std::uint32_t sequence) {
    std::lock_guard lk(m_);
    Exposure e;
    if (queued_.empty() || drop_sequences_.erase(sequence) > 0) {
      e.state = state_;
      return e;
    }
    history_.push_back(queued_.front());
    queued_.pop_front();
    const std::size_t keep =
        static_cast<std::size_t>(std::max({exposure_latency_, gain_latency_, lens_latency_}) + 1);
    while (history_.size() > keep) history_.pop_front();
    // The request `latency` before the one this frame completes, if this stream queued one.
    auto back = [&](int latency) -> const lcb::RequestControls* {
      const auto l = static_cast<std::size_t>(latency);
      return history_.size() > l ? &history_[history_.size() - 1 - l] : nullptr;
    };
    if (const auto* r = back(exposure_latency_); r && r->exposure_us)
      state_.exposure_us = std::clamp(*r->exposure_us, info_.min_exposure_us, info_.max_exposure_us);
    if (const auto* r = back(exposure_latency_); r && r->frame_duration_us)
      state_.frame_duration_us = std::max<std::int64_t>(
          *r->frame_duration_us, static_cast<std::int64_t>(1e6 / info_.max_frame_rate_hz));
    if (const auto* r = back(gain_latency_); r && r->analogue_gain)
      state_.gain = std::clamp(*r->analogue_gain, info_.min_gain, info_.max_gain);
    if (const auto* r = back(lens_latency_); r && r->lens_dioptre && info_.has_lens)
      state_.lens_dioptre = std::clamp(*r->lens_dioptre, info_.min_dioptre, info_.max_dioptre);
    e.has_request = true;
    e.state = state_;
    return e;
  }

  // The frame as the rig simulator renders it, through the pattern and diffuser of the mock world
  // at the exposure start and the lens where the request put it.
  cv::Mat render(const SensorState& st, std::int64_t t0, std::uint32_t sequence) {
    const lcb::StreamFormat f = format();
    sim::OpticalState os;
    os.exposure_us = st.exposure_us;
    os.gain_db = 20 * std::log10(std::max(1e-6f, st.gain));
    os.frame_index = sequence;
    os.exposure_start_ns = t0;
    os.width = f.width;
    os.height = f.height;
    os.bit_depth = lcb::bit_depth_of_format(f.pixel_format);
    os.focus_start_mm = os.focus_end_mm = st.lens_dioptre * mm_per_dioptre_;
    if (world_ && world_->aperture)
      std::tie(os.aperture, os.aperture_slot) = mock::pattern_at(*world_->aperture, t0);
    if (world_ && world_->diffuser) os.diffuser_in = mock::diffuser_in_at(*world_->diffuser, t0);
    if (world_ && world_->renderer) return world_->renderer->render(os);
    return cv::Mat(f.height, f.width, CV_16UC1, cv::Scalar(0));
  }

  // The completed request: its buffer filled in the stream's format and unpacked as the real
  // session unpacks it, the metadata of what the sensor did, and its buffer back on the free list.
  void complete(const cv::Mat& image, const SensorState& st, std::uint32_t sequence, std::int64_t t0,
                std::int64_t ready_at) {
    const lcb::StreamFormat f = format();
    lcb::CompletedFrame c;
    c.sequence = sequence;
    c.sensor_timestamp_ns = t0;
    // The pipeline completes the request at the end of readout; rendering is the simulation's time.
    c.host_monotonic_ns = std::min(ready_at, monotonic_ns());
    c.exposure_us = st.exposure_us;
    c.analogue_gain = st.gain;
    if (info_.has_lens) c.lens_dioptre = st.lens_dioptre;
    try {
      const std::vector<std::uint8_t> payload = pack_raw(image, f);
      lcb::unpack_raw(payload.data(), payload.size(), f, c.image);
    } catch (const std::invalid_argument&) {
      c.ok = false;
    }
    std::lock_guard lk(m_);
    if (!started_) return;
    done_.push_back(std::move(c));
    ++free_buffers_;
    cv_.notify_all();
  }

  std::int64_t frame_ns() const {
    std::lock_guard lk(m_);
    return state_.frame_duration_us * 1000;
  }
  lcb::StreamFormat format() const {
    std::lock_guard lk(m_);
    return format_;
  }
  static void sleep_until(std::int64_t t_ns) {
    if (const std::int64_t now = monotonic_ns(); t_ns > now)
      std::this_thread::sleep_for(std::chrono::nanoseconds(t_ns - now));
  }

  std::shared_ptr<mock::World> world_;
  double mm_per_dioptre_ = 1;
  std::string id_;
  lcb::SensorInfo info_;
  int buffers_ = 4, exposure_latency_ = 2, gain_latency_ = 1, lens_latency_ = 1;
  std::int64_t readout_ns_ = 1'000'000;
  std::set<std::uint32_t> drop_sequences_;

  mutable std::mutex m_;
  std::condition_variable cv_;
  bool open_ = false, started_ = false;
  lcb::StreamFormat format_;
  SensorState state_;
  std::size_t free_buffers_ = 0;
  std::deque<lcb::RequestControls> queued_, history_;
  std::deque<lcb::CompletedFrame> done_;
  std::atomic<bool> running_{false};
  std::thread sensor_;
};

}  // namespace

std::vector<std::uint8_t> pack_raw(const cv::Mat& image, const lcb::StreamFormat& f) {
  const int bits = lcb::bit_depth_of_format(f.pixel_format);
  if (bits == 0 || image.type() != CV_16UC1 || image.cols != f.width || image.rows != f.height)
    throw std::invalid_argument("pack_raw: image does not match " + f.pixel_format);
  const std::size_t row = line_bytes(f.pixel_format, f.width);
  const std::size_t stride = f.stride > 0 ? static_cast<std::size_t>(f.stride) : row;
  std::vector<std::uint8_t> out(stride * static_cast<std::size_t>(f.height), 0);
  for (int y = 0; y < f.height; ++y) {
    const auto* src = image.ptr<std::uint16_t>(y);
    std::uint8_t* dst = out.data() + stride * static_cast<std::size_t>(y);
    if (bits == 8) {
      for (int x = 0; x < f.width; ++x) dst[x] = static_cast<std::uint8_t>(src[x]);
    } else if (!packed_format(f.pixel_format)) {
      for (int x = 0; x < f.width; ++x) {  // little-endian words
        dst[2 * x] = static_cast<std::uint8_t>(src[x] & 0xFF);
        dst[2 * x + 1] = static_cast<std::uint8_t>(src[x] >> 8);
      }
    } else {
      pack_line(src, f.width, bits, dst);
    }
  }
  return out;
}

std::unique_ptr<lcb::CameraSession> make_sim_libcamera_session(const std::string& name,
                                                               const nlohmann::json& cfg,
                                                               double mm_per_dioptre,
                                                               std::shared_ptr<mock::World> world) {
  return std::make_unique<SimLibcameraSession>(name, cfg, mm_per_dioptre, std::move(world));
}

}  // namespace psfcam::drivers
#endif
