// USB rig controller: wire encoding, and the link state machine and the three devices through a
// fake transport that plays the board's side of docs/usb-rig-protocol.md.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <deque>
#include <functional>
#include <map>
#include <mutex>
#include <thread>

#include "psfcam/drivers/usb/rig_controller.hpp"

namespace usb = psfcam::drivers::usb;
namespace drv = psfcam::drivers;
using namespace std::chrono_literals;

TEST(UsbRigProtocol, CrcMatchesTheCcittFalseCheckValue) {
  const char* check = "123456789";
  EXPECT_EQ(usb::crc16(reinterpret_cast<const std::uint8_t*>(check), 9), 0x29B1);
}

TEST(UsbRigProtocol, FramesRoundTripThroughGarbageSplitsAndCorruption) {
  const usb::Message a{0x12, 7, {1, 2, 3}}, b{0x92, 8, {}};
  auto fa = usb::encode_frame(a), fb = usb::encode_frame(b);
  auto bad = usb::encode_frame({0x30, 9, {4, 5}});
  bad[7] ^= 0xFF;  // corrupt the payload: the CRC no longer matches
  std::vector<std::uint8_t> stream{0x00, 0x13};
  stream.insert(stream.end(), fa.begin(), fa.end());
  stream.insert(stream.end(), bad.begin(), bad.end());
  stream.insert(stream.end(), fb.begin(), fb.end());
  usb::FrameDecoder d;
  std::vector<usb::Message> got;
  for (std::size_t i = 0; i < stream.size(); i += 5) {  // arrives in 5-byte pieces
    d.feed(stream.data() + i, std::min<std::size_t>(5, stream.size() - i));
    while (auto m = d.next()) got.push_back(*m);
  }
  ASSERT_EQ(got.size(), 2u);
  EXPECT_EQ(got[0].seq, 7);
  EXPECT_EQ(got[0].payload, a.payload);
  EXPECT_EQ(got[1].type, 0x92);
  EXPECT_EQ(d.crc_errors(), 1u);
}

TEST(UsbRigProtocol, PayloadReaderRejectsShortPayloads) {
  const auto p = usb::PayloadWriter().u16(0xBEEF).take();
  usb::PayloadReader r(p);
  EXPECT_EQ(r.u16(), 0xBEEF);
  EXPECT_THROW(r.u32(), std::out_of_range);
}

TEST(UsbRigProtocol, BoardClockKeepsTheShortestRoundTrip) {
  usb::BoardClock c;
  c.add_sample(1'000'000, 1'400'000, 100);   // board read 100 µs at host ≈ 1.2 ms (rtt 400 µs)
  c.add_sample(2'000'000, 2'100'000, 1100);  // rtt 100 µs: better; board 1100 µs at host 2.05 ms
  EXPECT_EQ(c.round_trip_ns(), 100'000);
  EXPECT_EQ(c.to_host_ns(1100), 2'050'000);
  c.add_sample(3'000'000, 3'900'000, 0);  // worse: ignored
  EXPECT_EQ(c.to_host_ns(1100), 2'050'000);
}

namespace {

// The board's side: a voice coil moving at the commanded speed, 8 pattern slots on a 16×8 panel,
// trigger line 0 echoed as a strobe edge on line 2 after 40 µs. Its clock runs 5 s ahead of the host's.
struct Board {
  std::mutex m;
  std::deque<std::uint8_t> to_host;
  bool present = true, answer = true, stale_first = false;
  int stops = 0;
  double pos_um = 0, target_um = 0, speed_um_s = 1;
  std::int64_t move_t0 = 0;
  double move_p0 = 0;
  std::map<int, std::vector<std::uint8_t>> pattern_bytes;
  std::map<int, std::uint16_t> committed_crc;
  int selected = -1;
  std::function<void(bool)> hotplug;

  static std::uint64_t now_us() { return static_cast<std::uint64_t>(drv::monotonic_ns() / 1000) + 5'000'000; }
  double position_now() {
    if (speed_um_s <= 0) return pos_um;
    const double t = static_cast<double>(drv::monotonic_ns() - move_t0) * 1e-9;
    const double d = target_um - move_p0;
    const double travelled = std::min(std::abs(d), speed_um_s * t);
    return move_p0 + (d >= 0 ? travelled : -travelled);
  }
  void reply(const usb::Message& req, std::vector<std::uint8_t> data, usb::Status st = usb::Status::ok) {
    data.insert(data.begin(), static_cast<std::uint8_t>(st));
    const auto f = usb::encode_frame({static_cast<std::uint8_t>(req.type | usb::kReplyBit), req.seq, data});
    to_host.insert(to_host.end(), f.begin(), f.end());
  }
  void handle(const usb::Message& req) {
    usb::PayloadReader r(req.payload);
    usb::PayloadWriter w;
    if (stale_first) {  // a late answer to an earlier request arrives first
      stale_first = false;
      usb::Message old = req;
      old.seq = static_cast<std::uint16_t>(req.seq - 1);
      reply(old, {});
    }
    switch (static_cast<usb::Command>(req.type)) {
      case usb::Command::hello: {
        usb::HelloReply h;
        h.protocol = usb::kProtocolVersion;
        h.fw_major = 1;
        h.fw_minor = 4;
        h.pattern_slots = 8;
        h.lcos_width = 16;
        h.lcos_height = 8;
        h.coil_min_um = 0;
        h.coil_max_um = 500;
        h.coil_max_speed_um_s = 20000;
        h.trigger_lines = 4;
        h.board_time_us = now_us();
        usb::write_hello(w, h);
        return reply(req, w.take());
      }
      case usb::Command::time:
        return reply(req, w.u64(now_us()).take());
      case usb::Command::coil_move: {
        const std::int32_t t = r.i32();
        const std::uint32_t v = r.u32();
        if (t < 0 || t > 500) return reply(req, {}, usb::Status::out_of_range);
        move_p0 = position_now();
        pos_um = move_p0;
        target_um = t;
        speed_um_s = v;
        move_t0 = drv::monotonic_ns();
        return reply(req, {});
      }
      case usb::Command::coil_stop:
        ++stops;
        pos_um = position_now();
        move_p0 = target_um = pos_um;
        return reply(req, {});
      case usb::Command::coil_status: {
        usb::CoilStatus s;
        const double p = position_now();
        s.position_um = static_cast<std::int32_t>(std::lround(p));
        s.moving = std::abs(p - target_um) > 0.5;
        s.board_time_us = now_us();
        usb::write_coil_status(w, s);
        return reply(req, w.take());
      }
      case usb::Command::pattern_write: {
        const int slot = r.u16();
        const std::uint32_t off = r.u32();
        auto& bytes = pattern_bytes[slot];
        const std::size_t n = r.left();
        if (bytes.size() < off + n) bytes.resize(off + n);
        std::memcpy(bytes.data() + off, req.payload.data() + 6, n);
        return reply(req, {});
      }
      case usb::Command::pattern_commit: {
        const int slot = r.u16();
        r.u16();
        r.u16();
        committed_crc[slot] = r.u16();
        return reply(req, {});
      }
      case usb::Command::pattern_select:
        selected = r.u16();
        return reply(req, w.u32(2000).take());  // stable in 2 ms
      case usb::Command::trigger_pulse: {
        const std::uint8_t line = r.u8();
        const std::uint64_t t = now_us();
        reply(req, w.u64(t).take());
        if (line == 0) {
          usb::PayloadWriter e;
          usb::write_edge(e, {2, true, t + 40});
          const auto f = usb::encode_frame({static_cast<std::uint8_t>(usb::Event::edge), 0, e.take()});
          to_host.insert(to_host.end(), f.begin(), f.end());
        }
        return;
      }
      default:
        return reply(req, {}, usb::Status::unknown_command);
    }
  }
  void unplug() {
    std::function<void(bool)> h;
    {
      std::lock_guard lk(m);
      present = false;
      h = hotplug;
    }
    if (h) h(false);
  }
};

class FakeTransport : public usb::UsbTransport {
 public:
  explicit FakeTransport(std::shared_ptr<Board> b) : b_(std::move(b)) {}
  void open() override {
    std::lock_guard lk(b_->m);
    if (!b_->present) throw usb::TransportError(drv::ErrorKind::lost, "no board");
    open_ = true;
    b_->to_host.clear();
  }
  void close() override { open_ = false; }
  bool is_open() const override { return open_; }
  void write(const std::vector<std::uint8_t>& bytes, std::chrono::milliseconds) override {
    std::lock_guard lk(b_->m);
    if (!b_->present) throw usb::TransportError(drv::ErrorKind::lost, "LIBUSB_ERROR_NO_DEVICE");
    decoder_.feed(bytes.data(), bytes.size());
    while (auto m = decoder_.next())
      if (b_->answer) b_->handle(*m);
  }
  std::size_t read(std::uint8_t* out, std::size_t cap, std::chrono::milliseconds timeout) override {
    {
      std::lock_guard lk(b_->m);
      if (!b_->present) throw usb::TransportError(drv::ErrorKind::lost, "LIBUSB_ERROR_NO_DEVICE");
      if (!b_->to_host.empty()) {
        const std::size_t n = std::min(cap, b_->to_host.size());
        std::copy_n(b_->to_host.begin(), n, out);
        b_->to_host.erase(b_->to_host.begin(), b_->to_host.begin() + static_cast<std::ptrdiff_t>(n));
        return n;
      }
    }
    std::this_thread::sleep_for(std::min(timeout, std::chrono::milliseconds(1)));
    return 0;
  }
  std::string describe() const override { return "fake-board"; }
  void set_hotplug_handler(std::function<void(bool)> h) override {
    std::lock_guard lk(b_->m);
    b_->hotplug = std::move(h);
  }

 private:
  std::shared_ptr<Board> b_;
  usb::FrameDecoder decoder_;
  bool open_ = false;
};

struct Rig {
  std::shared_ptr<Board> board = std::make_shared<Board>();
  std::shared_ptr<usb::RigController> ctl =
      std::make_shared<usb::RigController>(std::make_unique<FakeTransport>(board), 30ms, 3);
};

nlohmann::json trigger_cfg() {
  return {{"lines",
           {{{"name", "exposure"}, {"index", 0}, {"output", true}},
            {{"name", "strobe"}, {"index", 2}, {"output", false}}}}};
}

}  // namespace

TEST(UsbRigController, ConnectHandshakesAndStopsTheCoil) {
  Rig rig;
  auto focus = usb::make_usb_focus_actuator("focus", {}, rig.ctl);
  ASSERT_TRUE(focus->connected());
  EXPECT_EQ(rig.ctl->hello().fw_minor, 4);
  EXPECT_EQ(rig.board->stops, 1);
  EXPECT_DOUBLE_EQ(focus->limits().max_mm, 0.5);  // from the board's HELLO
  EXPECT_DOUBLE_EQ(focus->limits().max_speed_mm_s, 20.0);
}

TEST(UsbRigController, VoiceCoilMovesAndReadsBackWithHostTimestamps) {
  Rig rig;
  auto focus = usb::make_usb_focus_actuator("focus", {}, rig.ctl);
  focus->move_to(0.3, 10.0);  // 30 ms
  EXPECT_THROW(focus->move_to(0.6, 1.0), drv::DeviceError);
  const std::int64_t before = drv::monotonic_ns();
  const auto p = focus->position();
  const std::int64_t after = drv::monotonic_ns();
  EXPECT_TRUE(p.moving);
  // The board's clock runs 5 s ahead; mapped to host time the sample lies within the request
  // (± the best clock-sync round trip, at most a few ms on this fake).
  EXPECT_GE(p.host_monotonic_ns, before - 5'000'000);
  EXPECT_LE(p.host_monotonic_ns, after + 5'000'000);
  focus->wait_idle(1000ms);
  EXPECT_NEAR(focus->position().position_mm, 0.3, 0.001);
}

TEST(UsbRigController, ApertureUploadIsChunkedAndCommittedWithItsCrc) {
  Rig rig;
  auto aperture = usb::make_usb_aperture_modulator("aperture", {}, rig.ctl);
  cv::Mat p(4, 4, CV_32FC1, cv::Scalar(0));
  p(cv::Rect(0, 0, 2, 4)).setTo(1.0);
  aperture->upload(3, p);
  const auto& bytes = rig.board->pattern_bytes[3];
  ASSERT_EQ(bytes.size(), 16u * 8u);  // resampled to the panel
  EXPECT_EQ(bytes[0], 255);
  EXPECT_EQ(bytes[15], 0);
  EXPECT_EQ(rig.board->committed_crc[3], usb::crc16(bytes.data(), bytes.size()));
  const std::int64_t t0 = drv::monotonic_ns();
  const std::int64_t stable = aperture->select(3);
  EXPECT_GE(stable, t0 + 2'000'000);
  EXPECT_LE(stable, drv::monotonic_ns());
  EXPECT_EQ(rig.board->selected, 3);
  EXPECT_THROW(aperture->select(8), drv::DeviceError);
}

TEST(UsbRigController, TriggerPulseAndStrobeEdgeGiveTheLatency) {
  Rig rig;
  auto trigger = usb::make_usb_trigger_io("trigger", trigger_cfg(), rig.ctl);
  const std::int64_t lead = trigger->pulse("exposure", 100us);
  const auto edge = trigger->wait_edge("strobe", 100ms);
  ASSERT_TRUE(edge.has_value());
  EXPECT_TRUE(edge->rising);
  // Both instants are on the board's clock, so their difference is exact: 40 µs.
  EXPECT_EQ(edge->timestamp_ns - lead, 40'000);
  EXPECT_FALSE(trigger->wait_edge("strobe", 10ms).has_value());
}

TEST(UsbRigController, UnansweredRequestsTimeOutThenTheLinkIsLost) {
  Rig rig;
  auto focus = usb::make_usb_focus_actuator("focus", {}, rig.ctl);
  rig.board->answer = false;
  for (int i = 0; i < 2; ++i) {
    try {
      (void)focus->position();
      FAIL();
    } catch (const drv::DeviceError& e) {
      EXPECT_EQ(e.kind(), drv::ErrorKind::timeout);
    }
  }
  try {
    (void)focus->position();
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::lost);  // third in a row
  }
  EXPECT_EQ(rig.ctl->state(), usb::RigController::State::lost);
  rig.board->answer = true;
  focus->connect();
  EXPECT_TRUE(focus->connected());
  EXPECT_EQ(rig.ctl->counters().reconnects, 1u);
}

TEST(UsbRigController, UnplugIsLostForEveryDeviceAndReplugRecovers) {
  Rig rig;
  auto focus = usb::make_usb_focus_actuator("focus", {}, rig.ctl);
  auto trigger = usb::make_usb_trigger_io("trigger", trigger_cfg(), rig.ctl);
  focus->move_to(0.4, 1.0);
  rig.board->unplug();  // hot-plug "left" callback
  EXPECT_FALSE(focus->connected());
  try {
    trigger->pulse("exposure", 10us);
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::lost);
    EXPECT_EQ(e.device(), "trigger");
  }
  EXPECT_THROW(focus->connect(), drv::DeviceError);  // still unplugged
  rig.board->present = true;
  const int stops_before = rig.board->stops;
  focus->connect();
  EXPECT_TRUE(trigger->connected());              // one board, one link
  EXPECT_EQ(rig.board->stops, stops_before + 1);  // reconnect leaves the coil stopped
  EXPECT_EQ(rig.ctl->counters().unplugs, 1u);
}

TEST(UsbRigController, LateRepliesAreDiscardedAndRefusalsNamed) {
  Rig rig;
  auto focus = usb::make_usb_focus_actuator("focus", {{"max_mm", 0.5}}, rig.ctl);
  rig.board->stale_first = true;
  EXPECT_NO_THROW((void)focus->position());
  EXPECT_EQ(rig.ctl->counters().stale_replies, 1u);
  try {
    rig.ctl->transact("focus", usb::Command::coil_move, usb::PayloadWriter().i32(900).u32(10).take());
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::invalid_setting);
    EXPECT_NE(std::string(e.what()).find("out of range"), std::string::npos);
  }
}
