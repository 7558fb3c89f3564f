// LCoS-on-framebuffer aperture, backed by a plain file with configured geometry.
#include "psfcam/drivers/fbdev/fbdev_modulator.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <iterator>
#include <vector>

namespace fb = psfcam::drivers::fbdev;
namespace drv = psfcam::drivers;

namespace {

std::string temp_panel_path() {
  return (std::filesystem::temp_directory_path() / ("psfcam_lcos_" + std::to_string(::getpid()) + ".raw"))
      .string();
}

std::vector<std::uint8_t> read_all(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>()};
}

// 4×4 code: left half open, right half closed.
cv::Mat half_open() {
  cv::Mat p(4, 4, CV_32FC1, cv::Scalar(0));
  p(cv::Rect(0, 0, 2, 4)).setTo(1.0);
  return p;
}

}  // namespace

TEST(FbdevRender, BinaryCodeStaysBinaryWhenEnlargedIntoTheRegion) {
  fb::PanelGeometry g{16, 8, 8, 16, false};
  const auto bytes = fb::render_panel(half_open(), g, cv::Rect(4, 0, 8, 8), 1.0);
  ASSERT_EQ(bytes.size(), 16u * 8u);
  EXPECT_EQ(bytes[0 * 16 + 3], 0);    // outside the region: black
  EXPECT_EQ(bytes[0 * 16 + 4], 255);  // open half
  EXPECT_EQ(bytes[7 * 16 + 7], 255);
  EXPECT_EQ(bytes[7 * 16 + 8], 0);  // closed half
  EXPECT_EQ(bytes[3 * 16 + 12], 0);
}

TEST(FbdevRender, Rgb565AndXrgbCarryTheGreyLevel) {
  cv::Mat p(1, 1, CV_32FC1, cv::Scalar(1.0));
  const auto b16 = fb::render_panel(p, {1, 1, 16, 2, false}, cv::Rect(0, 0, 1, 1), 1.0);
  EXPECT_EQ(b16[0] | (b16[1] << 8), 0xFFFF);
  const auto b32 = fb::render_panel(p, {1, 1, 32, 4, false}, cv::Rect(0, 0, 1, 1), 1.0);
  EXPECT_EQ(b32[0], 255);
  EXPECT_EQ(b32[2], 255);
}

TEST(FbdevModulator, SelectWritesTheUploadedPatternToTheFile) {
  const std::string path = temp_panel_path();
  {
    auto m = fb::make_fbdev_modulator("aperture", {{"device", path},
                                                   {"create", true},
                                                   {"width", 8},
                                                   {"height", 4},
                                                   {"bits_per_pixel", 8},
                                                   {"switch_latency_ms", 1},
                                                   {"max_rate_hz", 1000}});
    ASSERT_TRUE(m->connected());
    EXPECT_EQ(m->limits().width, 8);
    m->upload(0, half_open());
    cv::Mat closed(4, 4, CV_32FC1, cv::Scalar(0));
    m->upload(1, closed);
    const std::int64_t before = drv::monotonic_ns();
    const std::int64_t stable = m->select(0);
    EXPECT_GE(stable, before + 1'000'000);  // switch latency 1 ms
    EXPECT_LE(stable, drv::monotonic_ns());
    EXPECT_EQ(m->selected(), 0);
    auto bytes = read_all(path);
    ASSERT_EQ(bytes.size(), 32u);
    EXPECT_EQ(bytes[0], 255);
    EXPECT_EQ(bytes[7], 0);
    m->select(1);
    bytes = read_all(path);
    EXPECT_EQ(bytes[0], 0);
    EXPECT_EQ(m->describe()["counters"]["selects"], 2);
    const cv::Mat back = m->pattern(0);
    EXPECT_EQ(cv::countNonZero(back != half_open()), 0);
  }
  std::filesystem::remove(path);
}

TEST(FbdevModulator, RateLimitSpacesSwitches) {
  const std::string path = temp_panel_path();
  {
    auto m = fb::make_fbdev_modulator("aperture", {{"device", path},
                                                   {"create", true},
                                                   {"width", 4},
                                                   {"height", 4},
                                                   {"switch_latency_ms", 0},
                                                   {"max_rate_hz", 50}});
    m->upload(0, half_open());
    const std::int64_t a = m->select(0);
    const std::int64_t b = m->select(0);
    EXPECT_GE(b - a, 19'000'000);  // 50 Hz: 20 ms apart (1 ms slack for clock reads)
  }
  std::filesystem::remove(path);
}

TEST(FbdevModulator, RejectsBadSlotsPatternsAndMissingFiles) {
  const std::string path = temp_panel_path();
  {
    auto m = fb::make_fbdev_modulator(
        "aperture", {{"device", path}, {"create", true}, {"width", 4}, {"height", 4}, {"slots", 2}});
    try {
      m->upload(2, half_open());
      FAIL();
    } catch (const drv::DeviceError& e) {
      EXPECT_EQ(e.field(), "slot");
    }
    cv::Mat too_bright(4, 4, CV_32FC1, cv::Scalar(2.0));
    EXPECT_THROW(m->upload(0, too_bright), drv::DeviceError);
    cv::Mat wrong_type(4, 4, CV_8UC1, cv::Scalar(1));
    EXPECT_THROW(m->upload(0, wrong_type), drv::DeviceError);
    EXPECT_THROW(m->select(1), drv::DeviceError);  // empty slot
  }
  std::filesystem::remove(path);
  auto missing =
      fb::make_fbdev_modulator("aperture", {{"device", "/nonexistent/fb9"}, {"width", 4}, {"height", 4}});
  EXPECT_FALSE(missing->connected());
  try {
    missing->connect();
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::lost);
  }
}
