// The real CameraSession: libcamera's CameraManager, one stream, requests recycled by the
// completion handler (which runs on libcamera's thread: it copies the image out and returns the
// request to the free list, so buffers are never held by the consumer).
#include <libcamera/libcamera.h>
#include <sys/mman.h>

#include <atomic>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <stdexcept>

#include "psfcam/drivers/libcamera/libcamera_camera.hpp"

namespace psfcam::drivers::libcamera_backend {
namespace {

namespace lc = libcamera;

class LibcameraSession final : public CameraSession {
 public:
  ~LibcameraSession() override { close(); }

  SensorInfo open(const std::string& id) override {
    close();
    manager_ = std::make_unique<lc::CameraManager>();
    if (manager_->start() != 0) throw std::runtime_error("CameraManager failed to start");
    const auto cameras = manager_->cameras();
    if (cameras.empty()) throw std::runtime_error("no camera found");
    camera_ = id.empty() ? cameras.front() : manager_->get(id);
    if (!camera_) {
      std::string list;
      for (const auto& c : cameras) list += (list.empty() ? "" : ", ") + c->id();
      throw std::runtime_error("no camera '" + id + "' (found: " + list + ")");
    }
    if (camera_->acquire() != 0) throw std::runtime_error("camera " + camera_->id() + " is in use");
    acquired_ = true;
    disconnected_ = false;
    camera_->disconnected.connect(this, &LibcameraSession::on_disconnected);
    camera_->requestCompleted.connect(this, &LibcameraSession::on_completed);

    SensorInfo info;
    info.id = camera_->id();
    const auto& props = camera_->properties();
    if (auto model = props.get(lc::properties::Model)) info.model = *model;
    if (auto area = props.get(lc::properties::PixelArraySize)) {
      info.max_width = static_cast<int>(area->width);
      info.max_height = static_cast<int>(area->height);
    }
    const auto& controls = camera_->controls();
    if (auto it = controls.find(&lc::controls::ExposureTime); it != controls.end()) {
      info.min_exposure_us = std::max(1, it->second.min().get<std::int32_t>());
      info.max_exposure_us = it->second.max().get<std::int32_t>();
    }
    if (auto it = controls.find(&lc::controls::AnalogueGain); it != controls.end()) {
      info.min_gain = it->second.min().get<float>();
      info.max_gain = it->second.max().get<float>();
    }
    if (auto it = controls.find(&lc::controls::FrameDurationLimits); it != controls.end()) {
      const auto shortest_us = it->second.min().get<std::int64_t>();
      if (shortest_us > 0) info.max_frame_rate_hz = 1e6 / static_cast<double>(shortest_us);
    }
    if (auto it = controls.find(&lc::controls::LensPosition); it != controls.end()) {
      info.has_lens = true;
      info.min_dioptre = it->second.min().get<float>();
      info.max_dioptre = it->second.max().get<float>();
    }
    auto raw = camera_->generateConfiguration({lc::StreamRole::Raw});
    if (raw && !raw->empty()) {
      for (const auto& f : raw->at(0).formats().pixelformats()) {
        info.pixel_formats.push_back(f.toString());
        info.bit_depth = std::max(info.bit_depth, bit_depth_of_format(f.toString()));
      }
      if (info.max_width == 0) {
        info.max_width = static_cast<int>(raw->at(0).size.width);
        info.max_height = static_cast<int>(raw->at(0).size.height);
      }
    }
    return info;
  }

  void close() override {
    stop();
    if (camera_) {
      camera_->requestCompleted.disconnect(this);
      camera_->disconnected.disconnect(this);
      if (acquired_) camera_->release();
      acquired_ = false;
      camera_.reset();
    }
    if (manager_) manager_->stop();
    manager_.reset();
  }

  StreamFormat configure(const std::string& role, int width, int height, int bit_depth) override {
    if (!camera_) throw std::runtime_error("camera not open");
    config_ =
        camera_->generateConfiguration({role == "raw" ? lc::StreamRole::Raw : lc::StreamRole::StillCapture});
    if (!config_ || config_->empty()) throw std::runtime_error("no configuration for role " + role);
    lc::StreamConfiguration& sc = config_->at(0);
    sc.size = lc::Size(static_cast<unsigned>(width), static_cast<unsigned>(height));
    // Prefer the deepest format that does not exceed the requested depth; unpacked before packed.
    std::string best;
    int best_bits = 0;
    for (const auto& f : sc.formats().pixelformats()) {
      const std::string name = f.toString();
      const int bits = bit_depth_of_format(name);
      const bool mono_or_raw = name[0] == 'R' || name[0] == 'S';
      if (!mono_or_raw || bits == 0 || bits > bit_depth) continue;
      const bool packed = name.find("_CSI2P") != std::string::npos;
      if (bits > best_bits || (bits == best_bits && !packed)) {
        best = name;
        best_bits = bits;
        sc.pixelFormat = f;
      }
    }
    if (best.empty())
      throw std::runtime_error("no raw or mono pixel format of ≤ " + std::to_string(bit_depth) + " bits");
    if (config_->validate() == lc::CameraConfiguration::Invalid)
      throw std::runtime_error("configuration invalid");
    if (camera_->configure(config_.get()) != 0) throw std::runtime_error("camera refused the configuration");
    stream_ = sc.stream();
    format_.width = static_cast<int>(sc.size.width);
    format_.height = static_cast<int>(sc.size.height);
    format_.stride = static_cast<int>(sc.stride);
    format_.pixel_format = sc.pixelFormat.toString();
    return format_;
  }

  void start(std::size_t buffers) override {
    if (!camera_ || !stream_) throw std::runtime_error("configure first");
    allocator_ = std::make_unique<lc::FrameBufferAllocator>(camera_);
    if (allocator_->allocate(stream_) < 0) throw std::runtime_error("buffer allocation failed");
    const auto& bufs = allocator_->buffers(stream_);
    const std::size_t n = std::min(buffers, bufs.size());
    std::lock_guard lk(m_);
    for (std::size_t i = 0; i < n; ++i) {
      auto req = camera_->createRequest(i);
      if (!req || req->addBuffer(stream_, bufs[i].get()) != 0)
        throw std::runtime_error("request setup failed");
      const auto& plane = bufs[i]->planes()[0];
      void* base = mmap(nullptr, plane.offset + plane.length, PROT_READ, MAP_SHARED, plane.fd.get(), 0);
      if (base == MAP_FAILED) throw std::runtime_error("mmap of a frame buffer failed");
      maps_.push_back({base, plane.offset + plane.length, plane.offset, plane.length});
      free_.push_back(req.get());
      requests_.push_back(std::move(req));
    }
    if (camera_->start() != 0) throw std::runtime_error("camera failed to start");
    started_ = true;
  }

  void stop() override {
    if (camera_ && started_) camera_->stop();
    started_ = false;
    std::lock_guard lk(m_);
    free_.clear();
    done_.clear();
    requests_.clear();
    for (const auto& m : maps_) munmap(m.base, m.size);
    maps_.clear();
    allocator_.reset();
  }

  bool queue(const RequestControls& c) override {
    lc::Request* req;
    {
      std::lock_guard lk(m_);
      if (free_.empty() || !started_) return false;
      req = free_.front();
      free_.pop_front();
    }
    req->reuse(lc::Request::ReuseBuffers);
    auto& ctl = req->controls();
    if (c.exposure_us) {
      ctl.set(lc::controls::AeEnable, false);
      ctl.set(lc::controls::ExposureTime, *c.exposure_us);
    }
    if (c.analogue_gain) ctl.set(lc::controls::AnalogueGain, *c.analogue_gain);
    if (c.lens_dioptre) ctl.set(lc::controls::LensPosition, *c.lens_dioptre);
    if (c.frame_duration_us) {
      const std::int64_t d[2] = {*c.frame_duration_us, *c.frame_duration_us};
      ctl.set(lc::controls::FrameDurationLimits, lc::Span<const std::int64_t, 2>(d));
    }
    return camera_->queueRequest(req) == 0;
  }

  std::optional<CompletedFrame> wait(std::chrono::milliseconds timeout) override {
    std::unique_lock lk(m_);
    if (!cv_.wait_for(lk, timeout, [&] { return !done_.empty() || disconnected_; })) return std::nullopt;
    if (done_.empty()) return std::nullopt;
    CompletedFrame f = std::move(done_.front());
    done_.pop_front();
    return f;
  }

  bool disconnected() const override { return disconnected_; }

 private:
  struct Map {
    void* base;
    std::size_t size, offset, length;
  };

  void on_disconnected() {
    disconnected_ = true;
    cv_.notify_all();
  }

  void on_completed(lc::Request* req) {
    CompletedFrame f;
    f.host_monotonic_ns = monotonic_ns();
    f.ok = req->status() == lc::Request::RequestComplete;
    const auto& meta = req->metadata();
    if (auto ts = meta.get(lc::controls::SensorTimestamp)) f.sensor_timestamp_ns = *ts;
    if (auto e = meta.get(lc::controls::ExposureTime)) f.exposure_us = *e;
    if (auto g = meta.get(lc::controls::AnalogueGain)) f.analogue_gain = *g;
    if (auto l = meta.get(lc::controls::LensPosition)) f.lens_dioptre = *l;
    lc::FrameBuffer* buffer = req->buffers().begin()->second;
    f.sequence = buffer->metadata().sequence;
    if (f.ok && buffer->metadata().status == lc::FrameMetadata::FrameSuccess) {
      const std::size_t i = static_cast<std::size_t>(req->cookie());
      try {
        std::lock_guard lk(m_);
        if (i < maps_.size())
          unpack_raw(static_cast<const std::uint8_t*>(maps_[i].base) + maps_[i].offset,
                     buffer->metadata().planes()[0].bytesused, format_, f.image);
      } catch (const std::invalid_argument&) {
        f.ok = false;
      }
    } else {
      f.ok = false;
    }
    std::lock_guard lk(m_);
    if (req->status() != lc::Request::RequestCancelled) done_.push_back(std::move(f));
    free_.push_back(req);
    cv_.notify_all();
  }

  std::unique_ptr<lc::CameraManager> manager_;
  std::shared_ptr<lc::Camera> camera_;
  std::unique_ptr<lc::CameraConfiguration> config_;
  std::unique_ptr<lc::FrameBufferAllocator> allocator_;
  lc::Stream* stream_ = nullptr;
  StreamFormat format_;
  std::vector<std::unique_ptr<lc::Request>> requests_;
  std::vector<Map> maps_;
  std::mutex m_;
  std::condition_variable cv_;
  std::deque<lc::Request*> free_;
  std::deque<CompletedFrame> done_;
  bool acquired_ = false, started_ = false;
  std::atomic<bool> disconnected_{false};
};

}  // namespace

std::unique_ptr<CameraSession> make_libcamera_session() { return std::make_unique<LibcameraSession>(); }

}  // namespace psfcam::drivers::libcamera_backend
