// Aravis backend against Aravis' own fake GigE Vision camera on loopback: discovery, settings,
// streaming with frame ids and timestamps, packet loss accounting, loss of the camera and
// reconnection. Every wait is bounded; every fake camera started is stopped.
#include "psfcam/drivers/aravis/aravis_camera.hpp"

#include <gtest/gtest.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <iostream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

using namespace std::chrono_literals;
namespace drv = psfcam::drivers;

namespace {

constexpr const char* kSerial = "PSFCAMIT";
constexpr const char* kAddress = "127.0.0.1";

// True when nothing holds the GVCP port on loopback (the fake camera binds 127.0.0.1:3956/udp).
bool gvcp_port_free() {
  const int fd = socket(AF_INET, SOCK_DGRAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_port = htons(3956);
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  const bool ok = bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
  close(fd);
  return ok;
}

// arv-fake-gv-camera on 127.0.0.1, optionally losing packets.
class FakeCamera {
 public:
  explicit FakeCamera(int lost_per_thousand = 0) { start(lost_per_thousand); }
  ~FakeCamera() { kill_now(); }
  FakeCamera(const FakeCamera&) = delete;
  FakeCamera& operator=(const FakeCamera&) = delete;

  void start(int lost_per_thousand) {
    // Another GigE Vision device on loopback would answer instead of ours: wait for it (bounded).
    for (int i = 0; i < 50 && !gvcp_port_free(); ++i) std::this_thread::sleep_for(100ms);
    if (!gvcp_port_free())
      throw std::runtime_error("UDP 127.0.0.1:3956 is taken by another GigE Vision device");
    pid_ = fork();
    if (pid_ == 0) {
      const std::string ratio = std::to_string(lost_per_thousand);
      std::vector<const char*> argv{ARV_FAKE_GV_CAMERA, "-i", kAddress, "-s", kSerial};
      if (lost_per_thousand > 0) {
        argv.push_back("-r");
        argv.push_back(ratio.c_str());
      }
      argv.push_back(nullptr);
      execv(ARV_FAKE_GV_CAMERA, const_cast<char* const*>(argv.data()));
      _exit(127);
    }
    // The fake camera answers GVCP within a few hundred ms; wait for it to bind its port.
    std::this_thread::sleep_for(700ms);
  }
  void kill_now() {
    if (pid_ <= 0) return;
    ::kill(pid_, SIGKILL);
    int status = 0;
    waitpid(pid_, &status, 0);
    pid_ = -1;
  }

 private:
  pid_t pid_ = -1;
};

nlohmann::json rig_entry() {
  return {{"backend", "aravis"}, {"address", kAddress}, {"control_probe_ms", 300}};
}

// Connects, retrying for a bounded time while the fake camera comes up.
std::unique_ptr<drv::Camera> open_camera(const nlohmann::json& cfg) {
  auto cam = psfcam::drivers::aravis::make_aravis_camera("camera", cfg);
  for (int i = 0; i < 20 && !cam->connected(); ++i) {
    std::this_thread::sleep_for(200ms);
    try {
      cam->connect();
    } catch (const drv::DeviceError&) {
    }
  }
  return cam;
}

drv::CameraSettings small_mono16(double fps) {
  drv::CameraSettings s;
  s.width = 256;
  s.height = 192;
  s.bit_depth = 16;
  s.exposure_us = 2000;
  s.frame_rate_hz = fps;
  s.trigger = drv::TriggerMode::free_run;
  return s;
}

std::vector<drv::Frame> grab(drv::Camera& cam, int n, std::chrono::milliseconds each = 2000ms) {
  std::vector<drv::Frame> out;
  for (int i = 0; i < n; ++i) {
    auto f = cam.wait_frame(each);
    if (!f) break;
    out.push_back(std::move(*f));
  }
  return out;
}

}  // namespace

TEST(AravisFakeCamera, OpensBySerialAddressAndIdAndDescribesIt) {
  FakeCamera fake;
  auto by_address = open_camera(rig_entry());
  ASSERT_TRUE(by_address->connected());
  const auto d = by_address->describe();
  EXPECT_EQ(d["backend"], "aravis");
  EXPECT_EQ(d["serial"], kSerial);
  EXPECT_EQ(d["protocol"], "GigEVision");
  EXPECT_NE(d["model"].get<std::string>().find("Fake"), std::string::npos);
  EXPECT_GT(d["limits"]["max_width"].get<int>(), 256);
  EXPECT_EQ(d["limits"]["bit_depth"], 16);  // the fake camera offers Mono8 and Mono16
  const std::string id = d["id"];
  by_address.reset();  // release control before the next open

  auto by_serial = open_camera({{"backend", "aravis"}, {"serial", kSerial}});
  ASSERT_TRUE(by_serial->connected());
  const std::string discovered_id = by_serial->describe()["id"];
  EXPECT_NE(discovered_id.find(kSerial), std::string::npos);
  by_serial.reset();

  auto by_id = open_camera({{"backend", "aravis"}, {"id", discovered_id}});
  EXPECT_TRUE(by_id->connected());
  EXPECT_EQ(by_id->describe()["serial"], kSerial);
}

TEST(AravisFakeCamera, RejectsSettingsTheCameraCannotDo) {
  FakeCamera fake;
  auto cam = open_camera(rig_entry());
  ASSERT_TRUE(cam->connected());
  try {
    cam->set({{"bit_depth", 12}});  // no Mono12 on the fake camera
    FAIL() << "Mono12 accepted";
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::invalid_setting);
    EXPECT_EQ(e.field(), "bit_depth");
  }
  try {
    cam->set({{"width", 100000}});
    FAIL() << "width beyond the sensor accepted";
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "width");
  }
  try {
    cam->set({{"trigger", "external"}, {"trigger_source", "Line7"}});
    FAIL() << "unknown trigger source accepted";
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "trigger_source");
  }
}

TEST(AravisFakeCamera, StreamsConsecutiveFramesWithIncreasingTimestamps) {
  FakeCamera fake;
  auto cam = open_camera(rig_entry());
  ASSERT_TRUE(cam->connected());
  const double fps = 50;
  cam->configure(small_mono16(fps));
  EXPECT_EQ(cam->get()["bit_depth"], 16);
  const std::int64_t t_start = drv::monotonic_ns();
  cam->start(6);
  auto frames = grab(*cam, 1);
  // Counted from the first delivered frame to the last, before stop(): a loaded host can lose the
  // loopback stream's first packets, and stop() counts the frames still in flight as failed.
  const auto at_first = cam->counters();
  for (auto& f : grab(*cam, 19)) frames.push_back(std::move(f));
  const auto at_last = cam->counters();
  cam->stop();
  ASSERT_EQ(frames.size(), 20u);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const auto& f = frames[i];
    EXPECT_EQ(f.image.type(), CV_16UC1);
    EXPECT_EQ(f.image.cols, 256);
    EXPECT_EQ(f.image.rows, 192);
    EXPECT_GE(f.host_monotonic_ns, t_start);
    EXPECT_LE(f.host_monotonic_ns, drv::monotonic_ns());
    EXPECT_GT(f.host_realtime_ns, 0);
    if (i == 0) continue;
    EXPECT_EQ(f.frame_id, frames[i - 1].frame_id + 1) << "frame " << i;
    EXPECT_GT(f.sensor_timestamp_ns, frames[i - 1].sensor_timestamp_ns);
    EXPECT_GT(f.host_monotonic_ns, frames[i - 1].host_monotonic_ns);
  }
  // The fake camera's frame clock follows AcquisitionFrameRate; over 19 periods the host arrival
  // times must span 19/fps within scheduling slack (±40 %: the machine is shared and loaded).
  const double span_s =
      static_cast<double>(frames.back().host_monotonic_ns - frames.front().host_monotonic_ns) * 1e-9;
  EXPECT_NEAR(span_s, 19 / fps, 0.4 * 19 / fps);
  std::cout << "19 frame periods at " << fps << " fps took " << span_s << " s on the host clock" << std::endl;
  EXPECT_EQ(at_last.delivered, 20u);
  EXPECT_EQ(at_last.dropped, at_first.dropped) << "frames lost between the first and the last";
  if (at_first.dropped > 0)
    std::cout << at_first.dropped << " buffer(s) failed before the first frame" << std::endl;
  EXPECT_EQ(cam->describe()["counters"]["delivered"], 20);
}

TEST(AravisFakeCamera, SoftwareTriggerGivesOneFramePerTrigger) {
  FakeCamera fake;
  auto cam = open_camera(rig_entry());
  ASSERT_TRUE(cam->connected());
  auto s = small_mono16(20);
  s.trigger = drv::TriggerMode::software;
  cam->configure(s);
  cam->start(4);
  EXPECT_FALSE(cam->wait_frame(300ms).has_value()) << "a frame came without a trigger";
  // The fake camera now and then loses a trigger command or answers it seconds late (it serves
  // GVCP from the loop that sends its frames): a trigger that gives no frame within 3 s is sent
  // once more.
  int got = 0, triggers = 0;
  for (int i = 0; i < 3; ++i) {
    for (int attempt = 0; attempt < 2; ++attempt) {
      cam->software_trigger();
      ++triggers;
      if (cam->wait_frame(3000ms)) {
        ++got;
        break;
      }
    }
  }
  cam->stop();
  EXPECT_EQ(got, 3) << triggers << " triggers";
  EXPECT_GE(cam->counters().timeouts, 1u);
}

TEST(AravisFakeCamera, CountsLostPacketsResendRequestsAndIncompleteFrames) {
  FakeCamera fake(/*lost_per_thousand=*/10);
  auto cam = open_camera(rig_entry());
  ASSERT_TRUE(cam->connected());
  cam->configure(small_mono16(30));
  cam->start(8);
  const auto frames = grab(*cam, 12, 3000ms);
  cam->stop();
  const auto d = cam->describe()["counters"];
  std::cout << "counters with 1 % packet loss: " << d.dump() << " frames " << frames.size() << std::endl;
  // 256×192×2 bytes is over 60 packets a frame; at 1 % loss most frames lose one, so zero missing
  // packets or zero resend requests would mean the loss is not seen. The fake camera does not
  // answer resend requests (resent_packets stays 0), so those frames end incomplete and must be
  // counted as dropped.
  EXPECT_GT(d["missing_packets"].get<std::uint64_t>(), 0u);
  EXPECT_GT(d["resend_requests"].get<std::uint64_t>(), 0u);
  EXPECT_GT(d["incomplete_frames"].get<std::uint64_t>(), 0u);
  EXPECT_GE(d["dropped"].get<std::uint64_t>(), d["incomplete_frames"].get<std::uint64_t>());
  EXPECT_GE(frames.size(), 6u);
  // Every frame is either delivered, or counted as dropped (incomplete or id gap).
  ASSERT_FALSE(frames.empty());
  const auto span = frames.back().frame_id - frames.front().frame_id + 1;
  EXPECT_LE(span, frames.size() + d["dropped"].get<std::uint64_t>());
}

TEST(AravisFakeCamera, ReportsLostWhenTheCameraDiesAndRecoversOnConnect) {
  FakeCamera fake;
  auto cam = open_camera(rig_entry());
  ASSERT_TRUE(cam->connected());
  cam->configure(small_mono16(40));
  cam->start(6);
  ASSERT_EQ(grab(*cam, 5).size(), 5u);

  fake.kill_now();
  const auto t0 = std::chrono::steady_clock::now();
  bool lost = false;
  // wait_frame must give up on its own: the probe fires after control_probe_ms without frames.
  for (int i = 0; i < 20 && !lost; ++i) {
    try {
      (void)cam->wait_frame(500ms);
    } catch (const drv::DeviceError& e) {
      lost = e.kind() == drv::ErrorKind::lost;
      EXPECT_EQ(e.device(), "camera");
    }
  }
  const double detect_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  ASSERT_TRUE(lost) << "no DeviceError(lost) within " << detect_s << " s";
  std::cout << "camera loss reported " << detect_s << " s after the fake camera was killed" << std::endl;
  EXPECT_LT(detect_s, 8.0);
  EXPECT_FALSE(cam->connected());
  EXPECT_THROW(cam->connect(), drv::DeviceError);  // nothing to reconnect to yet

  fake.start(0);
  bool back = false;
  for (int i = 0; i < 20 && !back; ++i) {
    try {
      cam->connect();
      back = true;
    } catch (const drv::DeviceError&) {
      std::this_thread::sleep_for(250ms);
    }
  }
  ASSERT_TRUE(back);
  // The restarted camera came up at its defaults (512×512 Mono8); the driver re-applied ours.
  EXPECT_EQ(cam->describe()["pixel_format"], "Mono16");
  cam->start(6);
  const auto frames = grab(*cam, 5);
  cam->stop();
  ASSERT_EQ(frames.size(), 5u);
  EXPECT_EQ(frames[0].image.cols, 256);
  EXPECT_EQ(frames[0].image.rows, 192);
  EXPECT_EQ(cam->describe()["counters"]["reconnects"], 1);
}
