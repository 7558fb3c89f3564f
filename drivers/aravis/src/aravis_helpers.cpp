// Pure helpers of the Aravis backend: configuration parsing, mono unpacking, frame-id unwrapping.
// No Aravis calls here, so they are unit-tested without a camera.
#include <cstring>
#include <stdexcept>

#include "psfcam/drivers/aravis/aravis_camera.hpp"

namespace psfcam::drivers::aravis {
namespace {

[[noreturn]] void bad_field(const std::string& device, const std::string& field,
                            const std::string& expected) {
  throw DeviceError(ErrorKind::invalid_setting, device,
                    "devices." + device + "." + field + ": expected " + expected, field);
}

std::string optional_string(const std::string& device, const nlohmann::json& cfg, const char* key) {
  if (!cfg.contains(key)) return {};
  if (!cfg[key].is_string() || cfg[key].get<std::string>().empty())
    bad_field(device, key, "a non-empty string");
  return cfg[key].get<std::string>();
}

}  // namespace

AravisCameraConfig parse_aravis_config(const std::string& device, const nlohmann::json& cfg) {
  if (!cfg.is_object()) bad_field(device, "", "an object");
  AravisCameraConfig c;
  c.id = optional_string(device, cfg, "id");
  c.serial = optional_string(device, cfg, "serial");
  c.address = optional_string(device, cfg, "address");
  if (c.id.empty() && c.serial.empty() && c.address.empty())
    bad_field(device, "id", "one of \"id\", \"serial\" or \"address\" to say which camera to open");
  if (cfg.contains("bit_depth")) {
    if (!cfg["bit_depth"].is_number_integer() || mono_pixel_format(cfg["bit_depth"].get<int>()).empty())
      bad_field(device, "bit_depth", "8, 10, 12 or 16");
    c.bit_depth = cfg["bit_depth"].get<int>();
    c.bit_depth_given = true;
  }
  if (cfg.contains("packet_size")) {
    if (!cfg["packet_size"].is_number_integer() || cfg["packet_size"].get<int>() < 0 ||
        cfg["packet_size"].get<int>() > 16384)
      bad_field(device, "packet_size", "an integer in [0, 16384] bytes (0 = negotiate)");
    c.packet_size = cfg["packet_size"].get<int>();
  }
  if (cfg.contains("packet_resend")) {
    if (!cfg["packet_resend"].is_boolean()) bad_field(device, "packet_resend", "true or false");
    c.packet_resend = cfg["packet_resend"].get<bool>();
  }
  if (cfg.contains("control_probe_ms")) {
    if (!cfg["control_probe_ms"].is_number_integer() || cfg["control_probe_ms"].get<int>() < 10)
      bad_field(device, "control_probe_ms", "an integer ≥ 10 (milliseconds)");
    c.control_probe_ms = cfg["control_probe_ms"].get<int>();
  }
  return c;
}

std::string mono_pixel_format(int bit_depth) {
  switch (bit_depth) {
    case 8:
      return "Mono8";
    case 10:
      return "Mono10";
    case 12:
      return "Mono12";
    case 16:
      return "Mono16";
    default:
      return {};
  }
}

void unpack_mono(const std::uint8_t* data, std::size_t size, const std::string& pixel_format, int width,
                 int height, cv::Mat& out) {
  if (width <= 0 || height <= 0) throw std::invalid_argument("unpack_mono: empty geometry");
  const auto pixels = static_cast<std::size_t>(width) * static_cast<std::size_t>(height);
  out.create(height, width, CV_16UC1);
  auto need = [&](std::size_t bytes) {
    if (size < bytes)
      throw std::invalid_argument("unpack_mono: " + pixel_format + " " + std::to_string(width) + "x" +
                                  std::to_string(height) + " needs " + std::to_string(bytes) +
                                  " bytes, got " + std::to_string(size));
  };
  if (pixel_format == "Mono8") {
    need(pixels);
    cv::Mat(height, width, CV_8UC1, const_cast<std::uint8_t*>(data)).convertTo(out, CV_16UC1);
  } else if (pixel_format == "Mono10" || pixel_format == "Mono12" || pixel_format == "Mono16") {
    // One little-endian 16-bit word per pixel: the host is little-endian (x86, arm64), so a copy.
    need(pixels * 2);
    if (out.isContinuous()) {
      std::memcpy(out.data, data, pixels * 2);
    } else {
      for (int y = 0; y < height; ++y)
        std::memcpy(out.ptr(y), data + static_cast<std::size_t>(y) * width * 2,
                    static_cast<std::size_t>(width) * 2);
    }
  } else if (pixel_format == "Mono12Packed") {
    // GigE Vision Mono12Packed: bytes B0 B1 B2 hold pixel a = B0<<4 | (B1 & 0x0F) and
    // pixel b = B2<<4 | (B1 >> 4). An odd width leaves half a group at the end of the image.
    need((pixels * 3 + 1) / 2);
    auto* dst = out.ptr<std::uint16_t>(0);
    std::size_t i = 0;
    const std::uint8_t* p = data;
    for (; i + 1 < pixels; i += 2, p += 3) {
      dst[i] = static_cast<std::uint16_t>((p[0] << 4) | (p[1] & 0x0F));
      dst[i + 1] = static_cast<std::uint16_t>((p[2] << 4) | (p[1] >> 4));
    }
    if (i < pixels) dst[i] = static_cast<std::uint16_t>((p[0] << 4) | (p[1] & 0x0F));
  } else {
    throw std::invalid_argument("unpack_mono: unsupported pixel format '" + pixel_format +
                                "' (expected Mono8, Mono10, Mono12, Mono12Packed or Mono16)");
  }
}

FrameIdTracker::Step FrameIdTracker::observe(std::uint64_t raw_id) {
  Step s;
  // GigE Vision never uses block id 0: Aravis gives it to a buffer it could not tie to a block (one
  // that failed before its leader came). Counting from it would make the next real id a gap of
  // tens of thousands of frames.
  if (raw_id == 0) {
    s.frame_id = have_last_ ? last_unwrapped_ : 0;
    return s;
  }
  if (!have_last_) {
    have_last_ = true;
    last_raw_ = raw_id;
    last_unwrapped_ = epoch_offset_ + raw_id;
    s.frame_id = last_unwrapped_;
    return s;
  }
  constexpr std::uint64_t k16 = 0xFFFF;
  std::uint64_t advance;
  if (raw_id > last_raw_) {
    advance = raw_id - last_raw_;
  } else if (last_raw_ <= k16 && raw_id <= k16 && last_raw_ - raw_id > k16 / 2) {
    // 16-bit wrap: ids run ... 65534, 65535, 1, 2 ... (0 is never used).
    advance = (k16 - last_raw_) + raw_id;
  } else {
    // The counter restarted; continue our 64-bit count after the last id we saw.
    s.restarted = true;
    epoch_offset_ = last_unwrapped_ + 1 - raw_id;
    last_raw_ = raw_id;
    last_unwrapped_ = epoch_offset_ + raw_id;
    s.frame_id = last_unwrapped_;
    return s;
  }
  s.missed = advance - 1;
  last_raw_ = raw_id;
  last_unwrapped_ += advance;
  s.frame_id = last_unwrapped_;
  return s;
}

std::int64_t realtime_to_monotonic_ns(std::int64_t realtime_ns, std::int64_t now_realtime_ns,
                                      std::int64_t now_monotonic_ns) {
  return now_monotonic_ns - (now_realtime_ns - realtime_ns);
}

}  // namespace psfcam::drivers::aravis
