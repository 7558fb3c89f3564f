// The simulated USB rig controller board ("transport": "sim"): the USB backend's devices run on
// it through make_rig as on a board, and it is wired to the mock camera.
#include <gtest/gtest.h>

#include <fstream>
#include <thread>

#include "psfcam/drivers/factory.hpp"

namespace drv = psfcam::drivers;
using namespace std::chrono_literals;

namespace {

nlohmann::json sim_usb_rig() {
  std::ifstream f(std::string(PSFCAM_SOURCE_DIR) + "/config/rigs/sim-voicecoil.json");
  nlohmann::json rig = nlohmann::json::parse(f);
  rig["optics"]["width"] = 64;
  rig["optics"]["height"] = 48;
  rig["scene"] = {{"name", "plane"}, {"seed", 1}};
  const nlohmann::json board = {{"backend", "usb"}, {"transport", "sim"}, {"serial", "UNIT"}};
  nlohmann::json trigger = board;
  trigger["lines"] = {{{"name", "exposure"}, {"index", 0}, {"output", true}},
                      {{"name", "strobe"}, {"index", 2}, {"output", false}},
                      {{"name", "camera_trigger"}, {"index", 3}, {"output", true}},
                      {{"name", "camera_strobe"}, {"index", 4}, {"output", false}}};
  trigger["sim_wiring"] = {{"camera_trigger", 3}, {"camera_strobe", 4}, {"loopback", {{0, 2}}}};
  nlohmann::json focus = board;
  focus["sim_board"] = {{"max_mm", 0.4}, {"max_speed_mm_s", 20}, {"uptime_s", 1000}};
  rig["devices"] = {{"camera", {{"backend", "mock"}, {"max_width", 64}, {"max_height", 48}}},
                    {"focus", focus},
                    {"aperture", board},
                    {"trigger", trigger}};
  return rig;
}

}  // namespace

TEST(SimUsbBoard, TheThreeDevicesShareOneConnectedBoard) {
  drv::Rig rig = drv::make_rig(sim_usb_rig());
  ASSERT_TRUE(rig.focus && rig.aperture && rig.trigger);
  EXPECT_EQ(rig.focus->backend(), "usb");
  EXPECT_TRUE(rig.focus->connected());
  EXPECT_TRUE(rig.aperture->connected());
  EXPECT_TRUE(rig.trigger->connected());
  // The board's HELLO: the travel set in sim_board (on the focus entry), read by every device.
  EXPECT_DOUBLE_EQ(rig.focus->limits().max_mm, 0.4);
  EXPECT_EQ(rig.aperture->limits().slots, 16);
  // One link: the counters of the aperture's requests show in the trigger's description.
  const auto before = rig.trigger->describe()["counters"]["link"]["requests"].get<int>();
  rig.aperture->select(1);
  EXPECT_EQ(rig.trigger->describe()["counters"]["link"]["requests"].get<int>(), before + 1);
}

TEST(SimUsbBoard, TheCoilMovesAtItsSpeedAndItsSamplesAreOnTheHostClock) {
  drv::Rig rig = drv::make_rig(sim_usb_rig());
  const std::int64_t t0 = drv::monotonic_ns();
  rig.focus->move_to(0.2, 10.0);  // 20 ms at 10 mm/s, plus the 1 ms latency and the ramps
  std::this_thread::sleep_for(8ms);
  const drv::PositionSample mid = rig.focus->position();
  EXPECT_TRUE(mid.moving);
  EXPECT_GT(mid.position_mm, 0.0);
  EXPECT_LT(mid.position_mm, 0.2);
  // The board's clock started 1000 s before the rig; its samples are mapped to the host's.
  EXPECT_GT(mid.host_monotonic_ns, t0);
  EXPECT_LT(mid.host_monotonic_ns, drv::monotonic_ns());
  rig.focus->wait_idle(2s);
  EXPECT_GE(drv::monotonic_ns() - t0, 20'000'000);
  EXPECT_NEAR(rig.focus->position().position_mm, 0.2, 1e-3);
  EXPECT_THROW(rig.focus->move_to(0.45, 10.0), drv::DeviceError);  // beyond the board's travel
}

TEST(SimUsbBoard, ALoopedBackPulseIsStampedOnTheBoardsClock) {
  drv::Rig rig = drv::make_rig(sim_usb_rig());
  const std::int64_t t = rig.trigger->pulse("exposure", 100us);
  const auto rise = rig.trigger->wait_edge("strobe", 100ms);
  ASSERT_TRUE(rise);
  EXPECT_TRUE(rise->rising);
  EXPECT_NEAR(static_cast<double>(rise->timestamp_ns - t) * 1e-3, 35.0, 1.01);  // 1 µs ticks
  const auto fall = rig.trigger->wait_edge("strobe", 100ms);
  ASSERT_TRUE(fall);
  EXPECT_FALSE(fall->rising);
  EXPECT_NEAR(static_cast<double>(fall->timestamp_ns - rise->timestamp_ns) * 1e-3, 100.0, 1.01);
  EXPECT_FALSE(rig.trigger->wait_edge("camera_strobe", 20ms));  // the camera is not streaming
}

TEST(SimUsbBoard, APulseOnTheCameraLineExposesAFrameWhoseStrobeComesBackAsAnEdge) {
  drv::Rig rig = drv::make_rig(sim_usb_rig());
  drv::CameraSettings s = rig.camera->settings();
  s.width = 64;
  s.height = 48;
  s.exposure_us = 1000;
  s.frame_rate_hz = 50;
  s.trigger = drv::TriggerMode::external;
  s.trigger_source = "Line0";
  rig.camera->configure(s);
  rig.camera->start(4);
  std::this_thread::sleep_for(20ms);
  const std::int64_t t = rig.trigger->pulse("camera_trigger", 50us);
  const auto strobe = rig.trigger->wait_edge("camera_strobe", 500ms);
  const auto frame = rig.camera->wait_frame(2s);
  rig.camera->stop();
  ASSERT_TRUE(strobe) << rig.camera->describe().dump() << "\n" << rig.trigger->describe().dump();
  EXPECT_TRUE(strobe->rising);
  // The pulse's edge, the cable and the camera's trigger latency, the strobe's: microseconds.
  EXPECT_GT(strobe->timestamp_ns, t);
  EXPECT_LT(strobe->timestamp_ns - t, 1'000'000);
  ASSERT_TRUE(frame);
}

TEST(SimUsbBoard, PatternsAreUploadedAndSelectedOverTheLink) {
  drv::Rig rig = drv::make_rig(sim_usb_rig());
  const cv::Mat pattern(32, 32, CV_32FC1, cv::Scalar(0.5));
  const auto before = rig.aperture->describe()["counters"]["link"]["requests"].get<int>();
  rig.aperture->upload(3, pattern);
  // 128×128 bytes in 512-byte chunks, and the commit.
  EXPECT_EQ(rig.aperture->describe()["counters"]["link"]["requests"].get<int>(), before + 32 + 1);
  const std::int64_t t = drv::monotonic_ns();
  const std::int64_t stable = rig.aperture->select(3);
  EXPECT_GE(stable - t, 5'000'000);  // the board's 5 ms switch
  EXPECT_EQ(rig.aperture->selected(), 3);
  EXPECT_THROW(rig.aperture->select(16), drv::DeviceError);
}

TEST(SimUsbBoard, EachRigHasItsOwnBoard) {
  drv::Rig a = drv::make_rig(sim_usb_rig());
  drv::Rig b = drv::make_rig(sim_usb_rig());
  a.focus->move_to(0.1, 20.0);
  a.focus->wait_idle(2s);
  EXPECT_NEAR(a.focus->position().position_mm, 0.1, 1e-3);
  EXPECT_NEAR(b.focus->position().position_mm, 0.0, 1e-3);
}

TEST(SimUsbBoard, BadSettingsAreRefusedByName) {
  nlohmann::json rig = sim_usb_rig();
  rig["devices"]["aperture"]["sim_board"] = {{"max_mm", 0.3}};  // the focus entry says 0.4
  try {
    drv::make_rig(rig);
    FAIL() << "conflicting sim_board settings accepted";
  } catch (const drv::DeviceError& e) {
    EXPECT_NE(std::string(e.what()).find("sim_board.max_mm"), std::string::npos) << e.what();
  }
  rig = sim_usb_rig();
  rig["devices"]["trigger"]["transport"] = "serial";
  EXPECT_THROW(drv::make_rig(rig), drv::DeviceError);
}
