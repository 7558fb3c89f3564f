// LCoS aperture on a framebuffer. Patterns are rendered into panel bytes at upload(), so select()
// is one write of a ready frame, then the panel's switch latency; the rate limit spaces switches.
#include "psfcam/drivers/fbdev/fbdev_modulator.hpp"

#include <fcntl.h>
#include <linux/fb.h>
#include <sys/ioctl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <thread>
#include <utility>

namespace psfcam::drivers::fbdev {

std::vector<std::uint8_t> render_panel(const cv::Mat& pattern, const PanelGeometry& panel,
                                       const cv::Rect& region, double gamma) {
  if (pattern.empty() || pattern.type() != CV_32FC1)
    throw std::invalid_argument("pattern: expected a CV_32FC1 image");
  if (region.width <= 0 || region.height <= 0 || region.x < 0 || region.y < 0 ||
      region.x + region.width > panel.width || region.y + region.height > panel.height)
    throw std::invalid_argument("region: outside the panel");
  cv::Mat t;
  const bool enlarging = region.width >= pattern.cols && region.height >= pattern.rows;
  cv::resize(pattern, t, region.size(), 0, 0, enlarging ? cv::INTER_NEAREST : cv::INTER_AREA);
  cv::Mat grey(panel.height, panel.width, CV_8UC1, cv::Scalar(0));
  cv::Mat roi = grey(region);
  for (int y = 0; y < t.rows; ++y) {
    const float* src = t.ptr<float>(y);
    auto* dst = roi.ptr<std::uint8_t>(y);
    for (int x = 0; x < t.cols; ++x) {
      const double v = std::clamp(static_cast<double>(src[x]), 0.0, 1.0);
      dst[x] = static_cast<std::uint8_t>(std::lround(255.0 * (gamma == 1.0 ? v : std::pow(v, 1.0 / gamma))));
    }
  }
  const int bytes_pp = panel.bits_per_pixel / 8;
  std::vector<std::uint8_t> out(static_cast<std::size_t>(panel.stride_bytes) * panel.height, 0);
  for (int y = 0; y < panel.height; ++y) {
    const auto* g = grey.ptr<std::uint8_t>(y);
    std::uint8_t* line = out.data() + static_cast<std::size_t>(y) * panel.stride_bytes;
    for (int x = 0; x < panel.width; ++x) {
      std::uint8_t* p = line + static_cast<std::size_t>(x) * bytes_pp;
      const std::uint8_t v = g[x];
      switch (panel.bits_per_pixel) {
        case 8:
          p[0] = v;
          break;
        case 16: {  // RGB565, little-endian
          const auto w = static_cast<std::uint16_t>(((v >> 3) << 11) | ((v >> 2) << 5) | (v >> 3));
          p[0] = static_cast<std::uint8_t>(w & 0xFF);
          p[1] = static_cast<std::uint8_t>(w >> 8);
          break;
        }
        case 24:
          p[0] = p[1] = p[2] = v;
          break;
        case 32:
          p[0] = p[1] = p[2] = v;
          p[3] = 0xFF;
          break;
        default:
          throw std::invalid_argument("bits_per_pixel: expected 8, 16, 24 or 32");
      }
    }
  }
  return out;
}

namespace {

// Closes a descriptor unless released (connect() may throw half-way).
struct FdGuard {
  int fd;
  ~FdGuard() {
    if (fd >= 0) ::close(fd);
  }
  int release() { return std::exchange(fd, -1); }
};

class FbdevModulator final : public ApertureModulator {
 public:
  FbdevModulator(const std::string& name, const nlohmann::json& cfg) : ApertureModulator(name), cfg_(cfg) {
    if (!cfg.contains("device") || !cfg["device"].is_string())
      bad("device", "a framebuffer device (/dev/fbN) or a file path");
    path_ = cfg["device"];
    limits_.slots = int_in(cfg, "slots", 16, 1, 4096);
    limits_.max_rate_hz = num_in(cfg, "max_rate_hz", 60.0, 0.01, 10000);
    limits_.switch_latency_ms = num_in(cfg, "switch_latency_ms", 20.0, 0, 10000);
    limits_.fill_factor = num_in(cfg, "fill_factor", 0.92, 0, 1);
    limits_.contrast = num_in(cfg, "contrast", 221.0, 1, 1e6);
    gamma_ = num_in(cfg, "gamma", 1.0, 0.1, 10);
    slots_.resize(static_cast<std::size_t>(limits_.slots));
    frames_.resize(slots_.size());
  }
  ~FbdevModulator() override { close_fd(); }

  std::string backend() const override { return "fbdev"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    int loaded = 0;
    for (const auto& s : slots_) loaded += s.empty() ? 0 : 1;
    return {{"backend", "fbdev"},
            {"model", panel_.real_framebuffer ? "LCoS on framebuffer " + path_ : "LCoS image file " + path_},
            {"kind", kind()},
            {"device", path_},
            {"capabilities", {"upload", "select", "pattern_readback"}},
            {"limits",
             {{"width", limits_.width},
              {"height", limits_.height},
              {"slots", limits_.slots},
              {"fill_factor", limits_.fill_factor},
              {"contrast", limits_.contrast},
              {"max_rate_hz", limits_.max_rate_hz},
              {"switch_latency_ms", limits_.switch_latency_ms},
              {"bits_per_pixel", panel_.bits_per_pixel},
              {"region", {region_.x, region_.y, region_.width, region_.height}}}},
            {"counters", {{"uploads", uploads_}, {"selects", selects_}, {"slots_loaded", loaded}}},
            {"selected", selected_},
            {"connected", fd_ >= 0},
            {"last_error", last_error_}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return {{"selected", selected_}};
  }
  void set(const nlohmann::json& s) override {
    if (!s.is_object()) bad("settings", "an object");
    for (const auto& [k, v] : s.items()) {
      if (k != "selected")
        throw DeviceError(ErrorKind::invalid_setting, name(), k + ": unknown setting (known: selected)", k);
      if (!v.is_number_integer())
        throw DeviceError(ErrorKind::invalid_setting, name(), "selected: expected a slot number", k);
    }
    if (s.contains("selected")) select(s["selected"].get<int>());
  }

  void connect() override {
    std::lock_guard lk(m_);
    close_fd();
    const bool create = cfg_.value("create", false);
    const int fd = ::open(path_.c_str(), O_RDWR | O_CLOEXEC | (create ? O_CREAT : 0), 0660);
    if (fd < 0) {
      last_error_ = "cannot open " + path_ + ": " + std::strerror(errno);
      throw DeviceError(ErrorKind::lost, name(), name() + ": " + last_error_);
    }
    FdGuard guard{fd};
    PanelGeometry g;
    fb_var_screeninfo var{};
    fb_fix_screeninfo fix{};
    if (ioctl(fd, FBIOGET_VSCREENINFO, &var) == 0 && ioctl(fd, FBIOGET_FSCREENINFO, &fix) == 0) {
      g.width = static_cast<int>(var.xres);
      g.height = static_cast<int>(var.yres);
      g.bits_per_pixel = static_cast<int>(var.bits_per_pixel);
      g.stride_bytes = static_cast<int>(fix.line_length);
      g.real_framebuffer = true;
    } else {
      // A plain file: the geometry comes from the rig profile.
      g.width = int_in(cfg_, "width", 0, 1, 16384);
      g.height = int_in(cfg_, "height", 0, 1, 16384);
      g.bits_per_pixel = int_in(cfg_, "bits_per_pixel", 8, 8, 32);
      g.stride_bytes = int_in(cfg_, "stride_bytes", g.width * g.bits_per_pixel / 8, 1, 1 << 20);
      const off_t size = static_cast<off_t>(g.stride_bytes) * g.height;
      struct stat st {};
      if (fstat(fd, &st) == 0 && st.st_size < size && ftruncate(fd, size) != 0)
        throw DeviceError(ErrorKind::io, name(),
                          name() + ": cannot size " + path_ + ": " + std::strerror(errno));
    }
    if (g.bits_per_pixel != 8 && g.bits_per_pixel != 16 && g.bits_per_pixel != 24 && g.bits_per_pixel != 32)
      bad("bits_per_pixel", "8, 16, 24 or 32 (the panel has " + std::to_string(g.bits_per_pixel) + ")");
    cv::Rect region(0, 0, g.width, g.height);
    if (cfg_.contains("region")) {
      const auto& r = cfg_["region"];
      if (!r.is_array() || r.size() != 4) bad("region", "[x, y, width, height]");
      region = cv::Rect(r[0].get<int>(), r[1].get<int>(), r[2].get<int>(), r[3].get<int>());
      if (region.x < 0 || region.y < 0 || region.width <= 0 || region.height <= 0 ||
          region.x + region.width > g.width || region.y + region.height > g.height)
        bad("region",
            "a rectangle inside the " + std::to_string(g.width) + "x" + std::to_string(g.height) + " panel");
    }
    fd_ = guard.release();
    panel_ = g;
    region_ = region;
    limits_.width = region.width;
    limits_.height = region.height;
    // Re-render what was uploaded before a reconnect (the geometry may have changed).
    for (std::size_t i = 0; i < slots_.size(); ++i)
      if (!slots_[i].empty()) frames_[i] = render_panel(slots_[i], panel_, region_, gamma_);
    if (selected_ >= 0) write_frame(frames_[static_cast<std::size_t>(selected_)]);
    last_error_.clear();
  }
  void disconnect() override {
    std::lock_guard lk(m_);
    close_fd();
  }
  bool connected() const override {
    std::lock_guard lk(m_);
    return fd_ >= 0;
  }

  ModulatorLimits limits() const override {
    std::lock_guard lk(m_);
    return limits_;
  }

  void upload(int slot, const cv::Mat& pattern) override {
    check_slot(slot);
    if (pattern.empty() || pattern.type() != CV_32FC1)
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "pattern: expected a CV_32FC1 transmittance image", "pattern");
    double lo = 0, hi = 0;
    cv::minMaxLoc(pattern, &lo, &hi);
    if (!(lo >= 0.0 && hi <= 1.0))
      throw DeviceError(ErrorKind::invalid_setting, name(), "pattern: transmittance must lie in [0, 1]",
                        "pattern");
    std::lock_guard lk(m_);
    require_open();
    const auto s = static_cast<std::size_t>(slot);
    slots_[s] = pattern.clone();
    frames_[s] = render_panel(pattern, panel_, region_, gamma_);
    ++uploads_;
    if (selected_ == slot) write_frame(frames_[s]);
  }

  std::int64_t select(int slot) override {
    check_slot(slot);
    std::unique_lock lk(m_);
    require_open();
    const auto s = static_cast<std::size_t>(slot);
    if (frames_[s].empty())
      throw DeviceError(ErrorKind::invalid_setting, name(),
                        "slot " + std::to_string(slot) + " holds no pattern", "slot");
    // Rate limit: the panel cannot switch faster than max_rate_hz.
    const auto min_gap_ns = static_cast<std::int64_t>(1e9 / limits_.max_rate_hz);
    const std::int64_t wait_ns = last_switch_ns_ + min_gap_ns - monotonic_ns();
    if (last_switch_ns_ > 0 && wait_ns > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(wait_ns));
    write_frame(frames_[s]);
    last_switch_ns_ = monotonic_ns();
    selected_ = slot;
    ++selects_;
    const std::int64_t stable_ns =
        last_switch_ns_ + static_cast<std::int64_t>(limits_.switch_latency_ms * 1e6);
    lk.unlock();
    const std::int64_t rest = stable_ns - monotonic_ns();
    if (rest > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(rest));
    return stable_ns;
  }
  int selected() const override {
    std::lock_guard lk(m_);
    return selected_;
  }
  cv::Mat pattern(int slot) const override {
    check_slot(slot);
    std::lock_guard lk(m_);
    return slots_[static_cast<std::size_t>(slot)].clone();
  }

 private:
  [[noreturn]] void bad(const std::string& field, const std::string& expected) const {
    throw DeviceError(ErrorKind::invalid_setting, name(),
                      "devices." + name() + "." + field + ": expected " + expected, field);
  }
  int int_in(const nlohmann::json& cfg, const char* key, int fallback, int lo, int hi) const {
    if (!cfg.contains(key)) {
      if (fallback < lo) bad(key, "an integer (required for a plain file)");
      return fallback;
    }
    if (!cfg[key].is_number_integer() || cfg[key].get<int>() < lo || cfg[key].get<int>() > hi)
      bad(key, "an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]");
    return cfg[key].get<int>();
  }
  double num_in(const nlohmann::json& cfg, const char* key, double fallback, double lo, double hi) const {
    if (!cfg.contains(key)) return fallback;
    if (!cfg[key].is_number() || !(cfg[key].get<double>() >= lo && cfg[key].get<double>() <= hi))
      bad(key, "a number in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]");
    return cfg[key].get<double>();
  }
  void check_slot(int slot) const {
    if (slot < 0 || slot >= limits_.slots)
      throw DeviceError(
          ErrorKind::invalid_setting, name(),
          "slot " + std::to_string(slot) + " is outside [0, " + std::to_string(limits_.slots - 1) + "]",
          "slot");
  }
  void require_open() const {
    if (fd_ < 0)
      throw DeviceError(ErrorKind::not_connected, name(), name() + " is not connected (" + path_ + ")");
  }
  void write_frame(const std::vector<std::uint8_t>& frame) {
    std::size_t done = 0;
    while (done < frame.size()) {
      const ssize_t n = pwrite(fd_, frame.data() + done, frame.size() - done, static_cast<off_t>(done));
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) {
        const int err = errno;
        last_error_ = "writing " + path_ + ": " + std::strerror(err);
        // The display went away (unplugged HDMI/DSI panel, driver unbound).
        const bool gone = err == ENODEV || err == ENXIO || err == EIO;
        if (gone) close_fd();
        throw DeviceError(gone ? ErrorKind::lost : ErrorKind::io, name(), name() + ": " + last_error_);
      }
      done += static_cast<std::size_t>(n);
    }
  }
  void close_fd() {
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }

  const nlohmann::json cfg_;
  std::string path_;
  mutable std::mutex m_;
  int fd_ = -1;
  PanelGeometry panel_;
  cv::Rect region_;
  ModulatorLimits limits_;
  double gamma_ = 1.0;
  std::vector<cv::Mat> slots_;
  std::vector<std::vector<std::uint8_t>> frames_;
  int selected_ = -1;
  std::int64_t last_switch_ns_ = 0;
  std::uint64_t uploads_ = 0, selects_ = 0;
  std::string last_error_;
};

}  // namespace

std::unique_ptr<ApertureModulator> make_fbdev_modulator(const std::string& name, const nlohmann::json& cfg) {
  auto m = std::make_unique<FbdevModulator>(name, cfg);
  try {
    m->connect();
  } catch (const DeviceError& e) {
    if (e.kind() == ErrorKind::invalid_setting) throw;  // a bad profile is the user's to fix now
  }
  return m;
}

}  // namespace psfcam::drivers::fbdev
