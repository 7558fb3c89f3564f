// The simulated libcamera sensor pipeline ("session": "sim"): the libcamera camera and its VCM run
// on it through make_rig as on a board, its frames rendered by the rig simulator.
#include <gtest/gtest.h>

#include <fstream>

#include "psfcam/drivers/factory.hpp"

namespace drv = psfcam::drivers;
using namespace std::chrono_literals;

namespace {

nlohmann::json sim_libcamera_rig() {
  std::ifstream f(std::string(PSFCAM_SOURCE_DIR) + "/config/rigs/sim-voicecoil.json");
  nlohmann::json rig = nlohmann::json::parse(f);
  rig["optics"]["width"] = 64;
  rig["optics"]["height"] = 48;
  rig["scene"] = {{"name", "plane"}, {"seed", 1}};
  rig["devices"] = {{"camera",
                     {{"backend", "libcamera"},
                      {"session", "sim"},
                      {"id", "sim-unit"},
                      {"sim_sensor",
                       {{"width", 64},
                        {"height", 48},
                        {"pixel_formats", {"SRGGB10_CSI2P", "SRGGB12_CSI2P"}},
                        {"control_latency_frames", {{"exposure", 2}, {"gain", 1}, {"lens", 2}}},
                        {"faults", {{"drop_sequences", {6}}}}}}}},
                    {"focus",
                     {{"backend", "libcamera"},
                      {"camera_id", "sim-unit"},
                      {"mm_per_dioptre", 0.05},
                      {"max_speed_dioptre_s", 400}}}};
  return rig;
}

}  // namespace

TEST(SimLibcameraSession, FramesCarryTheSensorsSequenceClockAndMeasuredLatency) {
  drv::Rig rig = drv::make_rig(sim_libcamera_rig());
  ASSERT_TRUE(rig.camera->connected());
  ASSERT_TRUE(rig.focus->connected());
  EXPECT_DOUBLE_EQ(rig.focus->limits().max_mm, 0.5);  // the sensor's 10 dioptres × 0.05 mm
  rig.camera->set({{"exposure_us", 2000}, {"frame_rate_hz", 100}, {"width", 64}, {"height", 48}});
  rig.camera->start(8);
  rig.focus->move_to(0.3, 5.0);  // a ramp: the lens changes with every frame
  std::vector<drv::Frame> frames;
  while (frames.size() < 20) {
    auto f = rig.camera->wait_frame(1000ms);
    ASSERT_TRUE(f);
    frames.push_back(std::move(*f));
  }
  rig.camera->stop();
  const nlohmann::json d = rig.camera->describe();
  EXPECT_EQ(d["stream"]["pixel_format"], "SRGGB12_CSI2P");  // the deepest, unpacked by unpack_raw
  // The sensor's lens latency of 2 frames is measured (the profile assumed the default 1).
  EXPECT_EQ(d["control_latency_frames"]["lens"], 2) << d.dump();
  // Sequence 6 was lost before a buffer: a gap, counted as a drop; the sensor clock runs at the
  // asked 100 fps from the frame the frame duration took effect.
  EXPECT_GE(d["counters"]["dropped"].get<int>(), 1);
  for (std::size_t i = 1; i < frames.size(); ++i) {
    EXPECT_NE(frames[i].frame_id, 6u);
    EXPECT_GT(frames[i].frame_id, frames[i - 1].frame_id);
    if (frames[i - 1].frame_id >= 3) {
      const auto gap = static_cast<std::int64_t>(frames[i].frame_id - frames[i - 1].frame_id);
      EXPECT_EQ(frames[i].sensor_timestamp_ns - frames[i - 1].sensor_timestamp_ns, gap * 10'000'000);
    }
  }
  EXPECT_EQ(frames.back().image.type(), CV_16UC1);
  EXPECT_EQ(frames.back().image.cols, 64);
  double lo = 0, hi = 0;
  cv::minMaxLoc(frames.back().image, &lo, &hi);
  EXPECT_GT(hi, 0.0);  // rendered, not an empty buffer
  EXPECT_LE(hi, 4095.0);
}

TEST(SimLibcameraSession, AnotherSessionIsRefusedNamingTheField) {
  nlohmann::json rig = sim_libcamera_rig();
  rig["devices"]["camera"]["session"] = "virtual";
  try {
    drv::make_rig(rig);
    FAIL() << "session 'virtual' accepted";
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "devices.camera.session");
  }
}
