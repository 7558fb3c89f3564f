// Pure parts of the Aravis backend: configuration, mono unpacking, frame-id unwrapping.
#include <gtest/gtest.h>

#include "psfcam/drivers/aravis/aravis_camera.hpp"

namespace arv = psfcam::drivers::aravis;
namespace drv = psfcam::drivers;

TEST(AravisConfig, NeedsAnIdentityAndValidatesBitDepth) {
  EXPECT_THROW(arv::parse_aravis_config("camera", {{"backend", "aravis"}}), drv::DeviceError);
  const auto c = arv::parse_aravis_config("camera", {{"serial", "GV01"}, {"bit_depth", 16}});
  EXPECT_EQ(c.serial, "GV01");
  EXPECT_EQ(c.bit_depth, 16);
  EXPECT_TRUE(c.bit_depth_given);
  try {
    arv::parse_aravis_config("camera", {{"id", "x"}, {"bit_depth", 14}});
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "bit_depth");
  }
}

TEST(AravisUnpack, Mono8WidensToSixteenBits) {
  const std::uint8_t data[6] = {0, 1, 127, 128, 254, 255};
  cv::Mat out;
  arv::unpack_mono(data, sizeof data, "Mono8", 3, 2, out);
  ASSERT_EQ(out.type(), CV_16UC1);
  EXPECT_EQ(out.at<std::uint16_t>(0, 2), 127);
  EXPECT_EQ(out.at<std::uint16_t>(1, 2), 255);
}

TEST(AravisUnpack, Mono12PackedFollowsGigEVisionLayout) {
  // Pixels 0xABC and 0x123: B0 = 0xAB, B1 = (0x3 << 4) | 0xC, B2 = 0x12.
  const std::uint8_t data[3] = {0xAB, 0x3C, 0x12};
  cv::Mat out;
  arv::unpack_mono(data, sizeof data, "Mono12Packed", 2, 1, out);
  EXPECT_EQ(out.at<std::uint16_t>(0, 0), 0xABC);
  EXPECT_EQ(out.at<std::uint16_t>(0, 1), 0x123);
}

TEST(AravisUnpack, Mono16IsCopiedAndShortPayloadRejected) {
  const std::uint16_t px[4] = {1, 4095, 65535, 300};
  cv::Mat out;
  arv::unpack_mono(reinterpret_cast<const std::uint8_t*>(px), sizeof px, "Mono16", 2, 2, out);
  EXPECT_EQ(out.at<std::uint16_t>(1, 0), 65535);
  EXPECT_THROW(arv::unpack_mono(reinterpret_cast<const std::uint8_t*>(px), 6, "Mono16", 2, 2, out),
               std::invalid_argument);
  EXPECT_THROW(arv::unpack_mono(reinterpret_cast<const std::uint8_t*>(px), sizeof px, "RGB8", 2, 2, out),
               std::invalid_argument);
}

TEST(FrameIdTracker, CountsGapsAsMissedFrames) {
  arv::FrameIdTracker t;
  EXPECT_EQ(t.observe(10).missed, 0u);
  EXPECT_EQ(t.observe(11).missed, 0u);
  const auto s = t.observe(14);
  EXPECT_EQ(s.missed, 2u);
  EXPECT_EQ(s.frame_id, 14u);
}

TEST(FrameIdTracker, UnwrapsSixteenBitBlockIdsSkippingZero) {
  arv::FrameIdTracker t;
  t.observe(65534);
  EXPECT_EQ(t.observe(65535).frame_id, 65535u);
  const auto s = t.observe(1);  // GigE Vision 1.x: 65535 → 1, id 0 is never sent
  EXPECT_EQ(s.missed, 0u);
  EXPECT_EQ(s.frame_id, 65536u);
  const auto g = t.observe(3);
  EXPECT_EQ(g.missed, 1u);
  EXPECT_EQ(g.frame_id, 65538u);
}

TEST(FrameIdTracker, CounterRestartIsNotADrop) {
  arv::FrameIdTracker t;
  t.observe(500);
  const auto s = t.observe(1);
  EXPECT_TRUE(s.restarted);
  EXPECT_EQ(s.missed, 0u);
  EXPECT_EQ(s.frame_id, 501u);  // the 64-bit count keeps increasing
  EXPECT_EQ(t.observe(2).frame_id, 502u);
}

// A failed buffer Aravis could not tie to a block carries id 0: neither the first id of the
// stream (the next real one would be a gap of 65 400 frames, as CI once counted) nor a step.
TEST(FrameIdTracker, IdZeroOfAFailedBufferIsNoFrameOfTheCount) {
  arv::FrameIdTracker t;
  EXPECT_EQ(t.observe(0).missed, 0u);
  EXPECT_EQ(t.observe(65401).missed, 0u);
  EXPECT_EQ(t.observe(0).missed, 0u);
  const auto s = t.observe(65402);
  EXPECT_EQ(s.missed, 0u);
  EXPECT_FALSE(s.restarted);
  EXPECT_EQ(t.observe(65404).missed, 1u);
}

TEST(AravisClock, RealtimeStampMapsToMonotonic) {
  // A buffer stamped 3 ms before "now" on the realtime clock arrived 3 ms before now on monotonic.
  EXPECT_EQ(arv::realtime_to_monotonic_ns(1'000'000'000'000 - 3'000'000, 1'000'000'000'000, 42'000'000'000),
            42'000'000'000 - 3'000'000);
}
