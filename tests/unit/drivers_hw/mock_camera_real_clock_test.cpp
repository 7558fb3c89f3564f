// The simulated camera with "clock": "real": frames on the host's steady clock, pre-rendered
// pictures, a bounded pool that drops when the consumer does not take its frames.
#include <gtest/gtest.h>

#include <fstream>
#include <thread>

#include "psfcam/drivers/factory.hpp"
#include "psfcam/drivers/mock/mock.hpp"

namespace drv = psfcam::drivers;
using namespace std::chrono_literals;

namespace {

nlohmann::json small_rig(const nlohmann::json& camera_extra) {
  std::ifstream f(std::string(PSFCAM_SOURCE_DIR) + "/config/rigs/sim-voicecoil.json");
  nlohmann::json rig = nlohmann::json::parse(f);
  rig["optics"]["width"] = 64;
  rig["optics"]["height"] = 48;
  rig["scene"] = {{"name", "plane"}, {"seed", 1}};
  nlohmann::json cam = {
      {"backend", "mock"}, {"max_width", 64}, {"max_height", 48}, {"max_frame_rate_hz", 120}};
  cam.update(camera_extra);
  rig["devices"] = {{"camera", cam}, {"focus", rig["devices"]["focus"]}};
  return rig;
}

void free_run(drv::Camera& cam, double fps) {
  cam.set({{"exposure_us", 2000}, {"frame_rate_hz", fps}, {"trigger", "free_run"}});
}

// The focus actuator at rest at `mm`, and one planned exposure there (frame index 0).
void plan_at_rest(drv::Rig& rig, double mm) {
  rig.focus->move_to(mm, rig.focus->limits().max_speed_mm_s);
  rig.focus->wait_idle(5000ms);
  rig.camera->plan_hint()->prepare({{mm, mm, 2000, 0, 0}});
}

}  // namespace

TEST(MockCameraRealClock, ArrivalsAreOnTheHostClockOnePeriodApart) {
  drv::Rig rig = drv::make_rig(small_rig({{"clock", "real"}}));
  EXPECT_EQ(rig.camera->describe()["clock"], "real");
  free_run(*rig.camera, 100);
  plan_at_rest(rig, 0.2);
  const std::int64_t before = drv::monotonic_ns();
  rig.camera->start(16);
  std::vector<drv::Frame> frames;
  while (frames.size() < 12) {
    auto f = rig.camera->wait_frame(1000ms);
    ASSERT_TRUE(f);
    // Stamped on the host's clock when it was queued: never ahead of now, after the stream started.
    EXPECT_LE(f->host_monotonic_ns, drv::monotonic_ns());
    EXPECT_GT(f->host_monotonic_ns, before);
    frames.push_back(std::move(*f));
  }
  rig.camera->stop();
  // Exposures one period (10 ms) apart on the camera's clock, each arriving after its exposure
  // and readout (2 ms + 1 ms) have passed on the host's.
  for (std::size_t i = 1; i < frames.size(); ++i) {
    EXPECT_EQ(frames[i].frame_id, frames[i - 1].frame_id + 1);
    EXPECT_EQ(frames[i].sensor_timestamp_ns - frames[i - 1].sensor_timestamp_ns, 10'000'000);
    EXPECT_GE(frames[i].host_monotonic_ns - frames[i].sensor_timestamp_ns, 3'000'000);
  }
  // Over eleven periods the arrivals span about 110 ms on the host's clock (a loaded machine can
  // delay single ones; the span cannot be shorter than the exposures' own).
  EXPECT_GE(frames.back().host_monotonic_ns - frames.front().host_monotonic_ns, 100'000'000);
}

TEST(MockCameraRealClock, AConsumerThatDoesNotTakeItsFramesMakesTheCameraDrop) {
  drv::Rig rig = drv::make_rig(small_rig({{"clock", "real"}, {"buffers", 3}}));
  free_run(*rig.camera, 100);
  plan_at_rest(rig, 0.2);
  rig.camera->start(64);  // "buffers" caps what the consumer asks for
  EXPECT_EQ(rig.camera->describe()["buffers"], 3);
  std::this_thread::sleep_for(150ms);  // the consumer stalls: ~15 frames exposed, 3 buffers
  std::vector<std::uint64_t> ids;
  while (auto f = rig.camera->wait_frame(50ms)) {
    ids.push_back(f->frame_id);
    if (ids.size() >= 6) break;
  }
  rig.camera->stop();
  const drv::CameraCounters c = rig.camera->counters();
  EXPECT_GE(c.underruns, 5u);
  EXPECT_EQ(c.dropped, c.underruns);
  ASSERT_GE(ids.size(), 4u);
  // The three queued frames are the first ones; the next delivered one comes after a gap.
  EXPECT_EQ(ids[0], 1u);
  EXPECT_EQ(ids[2], 3u);
  EXPECT_GT(ids[3], 4u);
}

TEST(MockCameraRealClock, TheModelClockDoesNotDropForTheSameStall) {
  // The same stall with a pool as large as asked: nothing is lost (the default behaviour).
  drv::Rig rig = drv::make_rig(small_rig(nlohmann::json::object()));
  EXPECT_EQ(rig.camera->describe()["clock"], "model");
  free_run(*rig.camera, 100);
  rig.camera->start(64);
  std::this_thread::sleep_for(150ms);
  for (int i = 0; i < 4; ++i) ASSERT_TRUE(rig.camera->wait_frame(1000ms));
  rig.camera->stop();
  EXPECT_EQ(rig.camera->counters().dropped, 0u);
}

TEST(MockCameraRealClock, PrerenderedPicturesAreTheModelClockCamerasPicturesOfTheSameState) {
  // Both cameras at rest at the planned position: the first frame (index 0) of the model-clock
  // camera is rendered from the same optical state as the planned picture, noise included.
  std::vector<cv::Mat> first;
  for (const char* clock : {"model", "real"}) {
    drv::Rig rig = drv::make_rig(small_rig({{"clock", clock}}));
    free_run(*rig.camera, 50);
    plan_at_rest(rig, 0.25);
    rig.camera->start(8);
    auto f = rig.camera->wait_frame(2000ms);
    rig.camera->stop();
    // The real-clock camera delivered the picture it rendered when the plan arrived.
    if (std::string(clock) == "real") {
      EXPECT_EQ(rig.camera->describe()["prerendered"], 1);
    }
    ASSERT_TRUE(f);
    first.push_back(f->image.clone());
  }
  ASSERT_EQ(first[0].size(), first[1].size());
  EXPECT_EQ(cv::norm(first[0], first[1], cv::NORM_INF), 0.0);
  double lo = 0, hi = 0;
  cv::minMaxLoc(first[1], &lo, &hi);
  EXPECT_GT(hi, 0.0);  // a rendered picture, not an empty buffer
}

TEST(MockCameraRealClock, BadSettingsAreRefusedNamingTheField) {
  const auto refused = [](const nlohmann::json& extra) -> std::string {
    try {
      drv::make_rig(small_rig(extra));
    } catch (const drv::DeviceError& e) {
      return e.field();
    }
    return "";
  };
  EXPECT_EQ(refused({{"clock", "wall"}}), "devices.camera.clock");
  EXPECT_EQ(refused({{"clock", true}}), "devices.camera.clock");
  EXPECT_EQ(refused({{"buffers", 0}}), "devices.camera.buffers");
  EXPECT_EQ(refused({{"buffers", 2.5}}), "devices.camera.buffers");
  EXPECT_EQ(refused({{"prerender_frames", "many"}}), "devices.camera.prerender_frames");
  // bounded before anything is allocated: each picture and each buffer holds a whole frame
  EXPECT_EQ(refused({{"prerender_frames", 1001}}), "devices.camera.prerender_frames");
  EXPECT_EQ(refused({{"buffers", 1025}}), "devices.camera.buffers");
}
