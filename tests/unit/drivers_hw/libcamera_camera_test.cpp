// libcamera backend through a fake CameraSession that behaves like a sensor pipeline: controls
// take effect a fixed number of frames after their request, metadata reports what was applied.
#include "psfcam/drivers/libcamera/libcamera_camera.hpp"

#include <gtest/gtest.h>

#include <atomic>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <thread>

namespace lcb = psfcam::drivers::libcamera_backend;
namespace drv = psfcam::drivers;
using namespace std::chrono_literals;

TEST(LibcameraRaw, UnpacksCsi2Packed10And12Bit) {
  // 10-bit: pixels 0x3FF, 0x001, 0x200, 0x155 → MSBs FF 00 80 55, LSB byte 11 01 00 01 = 0b01000111.
  const std::uint8_t p10[5] = {0xFF, 0x00, 0x80, 0x55, 0x47};
  cv::Mat out;
  lcb::unpack_raw(p10, sizeof p10, {4, 1, 5, "SRGGB10_CSI2P"}, out);
  EXPECT_EQ(out.at<std::uint16_t>(0, 0), 0x3FF);
  EXPECT_EQ(out.at<std::uint16_t>(0, 1), 0x001);
  EXPECT_EQ(out.at<std::uint16_t>(0, 2), 0x200);
  EXPECT_EQ(out.at<std::uint16_t>(0, 3), 0x155);
  // 12-bit: pixels 0xABC, 0x123 → AB 12 (3<<4 | C).
  const std::uint8_t p12[3] = {0xAB, 0x12, 0x3C};
  lcb::unpack_raw(p12, sizeof p12, {2, 1, 3, "R12_CSI2P"}, out);
  EXPECT_EQ(out.at<std::uint16_t>(0, 0), 0xABC);
  EXPECT_EQ(out.at<std::uint16_t>(0, 1), 0x123);
}

TEST(LibcameraRaw, Csi2Packed10BitWidthNotAMultipleOfFour) {
  // Width 6: one whole group and a half-filled one (the sensor still sends its LSB byte).
  const std::uint8_t p[10] = {1, 2, 3, 4, 0x00, 0x40, 0x41, 0, 0, 0x0D};  // tail LSBs: 01, 11 → 0x101, 0x107
  cv::Mat out;
  lcb::unpack_raw(p, sizeof p, {6, 1, 10, "SBGGR10_CSI2P"}, out);
  EXPECT_EQ(out.at<std::uint16_t>(0, 3), 4 << 2);
  EXPECT_EQ(out.at<std::uint16_t>(0, 4), (0x40 << 2) | 1);
  EXPECT_EQ(out.at<std::uint16_t>(0, 5), (0x41 << 2) | 3);
  EXPECT_THROW(lcb::unpack_raw(p, 9, {6, 1, 10, "SBGGR10_CSI2P"}, out), std::invalid_argument);
}

TEST(LibcameraRaw, HonoursStrideAndRejectsShortPayloads) {
  const std::uint8_t r8[8] = {1, 2, 99, 99, 3, 4, 99, 99};  // 2×2, stride 4
  cv::Mat out;
  lcb::unpack_raw(r8, sizeof r8, {2, 2, 4, "R8"}, out);
  EXPECT_EQ(out.at<std::uint16_t>(1, 0), 3);
  EXPECT_THROW(lcb::unpack_raw(r8, 5, {2, 2, 4, "R8"}, out), std::invalid_argument);
  EXPECT_EQ(lcb::bit_depth_of_format("SBGGR12"), 12);
  EXPECT_EQ(lcb::bit_depth_of_format("YUYV"), 0);
}

TEST(ControlLatencyTracker, MeasuresTheFramesUntilAChangeShows) {
  lcb::ControlLatencyTracker t(5);
  EXPECT_EQ(t.latency_frames(), 5);  // assumed until measured
  // Requests 0..9 ask 1000 until request 4 asks 2000; the sensor shows it from frame 6. The first
  // value is no change (the sensor may already be there) and is not measured.
  for (std::uint64_t k = 0; k < 10; ++k) t.requested(k, k < 4 ? 1000 : 2000);
  for (std::uint64_t k = 0; k < 10; ++k) t.observed(k, k < 6 ? 1000 : 2000);
  EXPECT_EQ(t.latency_frames(), 2);
}

namespace {

// A sensor at 200 fps: controls requested in request k apply from frame k + 2 (exposure) and
// k + 1 (lens); frames carry the applied values in their metadata.
class FakeSession : public lcb::CameraSession {
 public:
  std::mutex m;
  std::condition_variable cv;
  std::deque<lcb::RequestControls> queued;
  std::deque<lcb::RequestControls> history;
  bool lost = false, started = false;
  std::uint32_t seq = 0;
  std::int32_t applied_exposure = 1000;
  float applied_lens = 0;
  std::thread sensor;
  std::atomic<bool> run{false};
  std::deque<lcb::CompletedFrame> done;

  lcb::SensorInfo open(const std::string&) override {
    lcb::SensorInfo i;
    i.id = "fake-imx";
    i.model = "fake sensor";
    i.max_width = 64;
    i.max_height = 48;
    i.bit_depth = 12;
    i.min_exposure_us = 10;
    i.max_exposure_us = 4000;
    i.max_gain = 16;
    i.max_frame_rate_hz = 250;
    i.has_lens = true;
    i.min_dioptre = 0;
    i.max_dioptre = 10;
    return i;
  }
  void close() override { stop(); }
  lcb::StreamFormat configure(const std::string&, int w, int h, int) override { return {w, h, w * 2, "R12"}; }
  void start(std::size_t) override {
    run = true;
    sensor = std::thread([this] {
      while (run) {
        std::this_thread::sleep_for(5ms);
        std::lock_guard lk(m);
        if (queued.empty()) continue;
        const auto c = queued.front();
        queued.pop_front();
        history.push_back(c);
        lcb::CompletedFrame f;
        f.sequence = seq++;
        f.sensor_timestamp_ns = drv::monotonic_ns() - 3'000'000;
        f.host_monotonic_ns = drv::monotonic_ns();
        // Apply the controls of the request two (exposure) and one (lens) frames back.
        const std::size_t n = history.size();
        if (n >= 3 && history[n - 3].exposure_us) applied_exposure = *history[n - 3].exposure_us;
        if (n >= 2 && history[n - 2].lens_dioptre) applied_lens = *history[n - 2].lens_dioptre;
        f.exposure_us = applied_exposure;
        f.analogue_gain = 1.0f;
        f.lens_dioptre = applied_lens;
        f.image = cv::Mat(4, 4, CV_16UC1, cv::Scalar(f.sequence));
        done.push_back(std::move(f));
        cv.notify_all();
      }
    });
  }
  void stop() override {
    run = false;
    if (sensor.joinable()) sensor.join();
  }
  bool queue(const lcb::RequestControls& c) override {
    std::lock_guard lk(m);
    queued.push_back(c);
    return true;
  }
  std::optional<lcb::CompletedFrame> wait(std::chrono::milliseconds timeout) override {
    std::unique_lock lk(m);
    if (!cv.wait_for(lk, timeout, [&] { return !done.empty(); })) return std::nullopt;
    auto f = std::move(done.front());
    done.pop_front();
    return f;
  }
  bool disconnected() const override { return lost; }
};

}  // namespace

TEST(LibcameraCamera, FramesCarryAppliedExposureAndLatencyIsMeasured) {
  auto session = std::make_unique<FakeSession>();
  FakeSession* s = session.get();
  auto cam = lcb::make_libcamera_camera("camera", {{"id", "fake-imx"}}, std::move(session));
  ASSERT_TRUE(cam->connected());
  cam->set({{"exposure_us", 1000}, {"frame_rate_hz", 100}, {"width", 32}, {"height", 16}});
  cam->start(3);
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(cam->wait_frame(500ms));
  cam->set({{"exposure_us", 2500}});
  int frames_until_new = 0;
  for (int i = 0; i < 20; ++i) {
    auto f = cam->wait_frame(500ms);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->image.type(), CV_16UC1);
    if (f->exposure_us == 2500) break;
    ++frames_until_new;
  }
  cam->stop();
  EXPECT_LT(frames_until_new, 20);
  // Requests already queued ahead (3 buffers) plus the sensor's 2-frame latency delay the change;
  // the tracker measures the sensor part from request index to frame index.
  EXPECT_EQ(cam->describe()["control_latency_frames"]["exposure"], 2);
  EXPECT_EQ(cam->counters().dropped, 0u);
  (void)s;
}

TEST(LibcameraCamera, LensMovesAsAPerRequestRampAndReadsBackFromMetadata) {
  auto session = std::make_unique<FakeSession>();
  auto cam = lcb::make_libcamera_camera(
      "camera", {{"id", "fake-imx"}, {"control_latency_frames", {{"lens", 1}}}}, std::move(session));
  auto lens = lcb::make_libcamera_lens(
      "focus", {{"camera_id", "fake-imx"}, {"mm_per_dioptre", 0.1}, {"max_speed_dioptre_s", 100}});
  ASSERT_TRUE(lens->connected());
  EXPECT_DOUBLE_EQ(lens->limits().max_mm, 1.0);  // 10 dioptres × 0.1 mm
  cam->set({{"exposure_us", 1000}, {"frame_rate_hz", 200}, {"width", 32}, {"height", 16}});
  cam->start(2);
  lens->move_to(0.5, 2.0);  // 5 dioptres at 20 dioptres/s: 250 ms
  EXPECT_TRUE(lens->moving());
  lens->wait_idle(2000ms);
  for (int i = 0; i < 6; ++i) ASSERT_TRUE(cam->wait_frame(500ms));
  cam->stop();
  // The metadata of the last frames reports the target (readback through the camera).
  EXPECT_NEAR(lens->position().position_mm, 0.5, 1e-6);
  EXPECT_THROW(lens->move_to(2.0, 1.0), drv::DeviceError);
  EXPECT_THROW(lcb::make_libcamera_lens("focus", {{"camera_id", "other"}}), drv::DeviceError);
}

TEST(LibcameraCamera, DisconnectIsLostAndSoftwareTriggerUnsupported) {
  auto session = std::make_unique<FakeSession>();
  FakeSession* s = session.get();
  auto cam = lcb::make_libcamera_camera("camera", {{"id", "fake-imx"}}, std::move(session));
  EXPECT_THROW(cam->software_trigger(), drv::DeviceError);
  EXPECT_THROW(cam->set({{"trigger", "software"}}), drv::DeviceError);
  cam->set({{"width", 32}, {"height", 16}, {"frame_rate_hz", 100}, {"exposure_us", 500}});
  cam->start(2);
  ASSERT_TRUE(cam->wait_frame(500ms));
  s->lost = true;
  try {
    for (int i = 0; i < 10; ++i) (void)cam->wait_frame(200ms);
    FAIL() << "no lost";
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::lost);
  }
  EXPECT_FALSE(cam->connected());
  s->lost = false;
  cam->connect();
  EXPECT_TRUE(cam->connected());
}
