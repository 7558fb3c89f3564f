// Raw payload unpacking and control-latency measurement: pure code, unit-tested without a camera.
#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstring>
#include <stdexcept>

#include "psfcam/drivers/libcamera/libcamera_camera.hpp"

namespace psfcam::drivers::libcamera_backend {

int bit_depth_of_format(const std::string& f) {
  // R8, R10, R12, SRGGB10, SBGGR12_CSI2P, SGRBG16, ...: the digits after the colour letters.
  std::size_t i = 0;
  while (i < f.size() && !std::isdigit(static_cast<unsigned char>(f[i]))) ++i;
  std::size_t j = i;
  while (j < f.size() && std::isdigit(static_cast<unsigned char>(f[j]))) ++j;
  if (i == j) return 0;
  const int bits = std::stoi(f.substr(i, j - i));
  return bits == 8 || bits == 10 || bits == 12 || bits == 14 || bits == 16 ? bits : 0;
}

void unpack_raw(const std::uint8_t* data, std::size_t size, const StreamFormat& f, cv::Mat& out) {
  const int bits = bit_depth_of_format(f.pixel_format);
  if (bits == 0 || f.width <= 0 || f.height <= 0)
    throw std::invalid_argument("unpack_raw: unsupported format '" + f.pixel_format + "'");
  const bool packed =
      f.pixel_format.size() > 6 && f.pixel_format.substr(f.pixel_format.size() - 6) == "_CSI2P";
  std::size_t row_bytes;
  if (bits == 8)
    row_bytes = static_cast<std::size_t>(f.width);
  else if (!packed)
    row_bytes = static_cast<std::size_t>(f.width) * 2;
  else if (bits == 10)
    row_bytes = (static_cast<std::size_t>(f.width) + 3) / 4 * 5;  // whole groups
  else if (bits == 12)
    row_bytes = (static_cast<std::size_t>(f.width) + 1) / 2 * 3;
  else
    throw std::invalid_argument("unpack_raw: CSI-2 packing of " + std::to_string(bits) +
                                " bits is not supported");
  const std::size_t stride = f.stride > 0 ? static_cast<std::size_t>(f.stride) : row_bytes;
  if (stride < row_bytes || size < stride * static_cast<std::size_t>(f.height - 1) + row_bytes)
    throw std::invalid_argument("unpack_raw: payload of " + std::to_string(size) +
                                " bytes is too short for " + f.pixel_format + " " + std::to_string(f.width) +
                                "x" + std::to_string(f.height));
  out.create(f.height, f.width, CV_16UC1);
  for (int y = 0; y < f.height; ++y) {
    const std::uint8_t* src = data + stride * static_cast<std::size_t>(y);
    auto* dst = out.ptr<std::uint16_t>(y);
    if (bits == 8) {
      for (int x = 0; x < f.width; ++x) dst[x] = src[x];
    } else if (!packed) {
      std::memcpy(dst, src, static_cast<std::size_t>(f.width) * 2);
    } else if (bits == 10) {
      // Four pixels' 8 MSBs, then one byte of their 2 LSBs (pixel 0 in bits 1:0). Whole groups
      // first, then the tail of a width that is not a multiple of 4.
      int x = 0;
      for (const std::uint8_t* g = src; x + 4 <= f.width; x += 4, g += 5) {
        dst[x] = static_cast<std::uint16_t>((g[0] << 2) | (g[4] & 0x3));
        dst[x + 1] = static_cast<std::uint16_t>((g[1] << 2) | ((g[4] >> 2) & 0x3));
        dst[x + 2] = static_cast<std::uint16_t>((g[2] << 2) | ((g[4] >> 4) & 0x3));
        dst[x + 3] = static_cast<std::uint16_t>((g[3] << 2) | (g[4] >> 6));
      }
      for (; x < f.width; ++x) {
        const std::uint8_t* g = src + (x / 4) * 5;
        dst[x] = static_cast<std::uint16_t>((g[x % 4] << 2) | ((g[4] >> (2 * (x % 4))) & 0x3));
      }
    } else {
      // Two pixels' 8 MSBs, then one byte of their 4 LSBs (pixel 0 in bits 3:0).
      int x = 0;
      for (const std::uint8_t* g = src; x + 2 <= f.width; x += 2, g += 3) {
        dst[x] = static_cast<std::uint16_t>((g[0] << 4) | (g[2] & 0xF));
        dst[x + 1] = static_cast<std::uint16_t>((g[1] << 4) | (g[2] >> 4));
      }
      if (x < f.width) {
        const std::uint8_t* g = src + (x / 2) * 3;
        dst[x] = static_cast<std::uint16_t>((g[0] << 4) | (g[2] & 0xF));
      }
    }
  }
}

void ControlLatencyTracker::requested(std::uint64_t request, double value) {
  // Only changes are measurable: the first value may already be the sensor's state.
  const bool change = last_requested_ && *last_requested_ != value;
  last_requested_ = value;
  if (!change) return;
  pending_.emplace_back(request, value);
  if (pending_.size() > 16) pending_.pop_front();
}

void ControlLatencyTracker::observed(std::uint64_t request, double value) {
  // The first frame whose metadata shows a pending change's value ends that change's latency.
  while (!pending_.empty() && pending_.front().first <= request) {
    const auto [asked_at, v] = pending_.front();
    if (std::abs(v - value) > 1e-6 * std::max(1.0, std::abs(v))) {
      if (pending_.size() > 1 && pending_[1].first <= request) {
        pending_.pop_front();  // superseded before it showed
        continue;
      }
      return;
    }
    measured_.push_back(static_cast<int>(request - asked_at));
    if (measured_.size() > 32) measured_.erase(measured_.begin());
    pending_.pop_front();
  }
}

int ControlLatencyTracker::latency_frames() const {
  if (measured_.empty()) return assumed_;
  std::vector<int> m = measured_;
  std::nth_element(m.begin(), m.begin() + static_cast<std::ptrdiff_t>(m.size() / 2), m.end());
  return m[m.size() / 2];
}

}  // namespace psfcam::drivers::libcamera_backend
