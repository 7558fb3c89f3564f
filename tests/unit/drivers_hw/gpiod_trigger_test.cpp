// gpiod trigger io through a fake GPIO chip: outputs are looped back to the input line with a fixed
// delay, as a camera's strobe follows its trigger.
#include "psfcam/drivers/gpiod/gpiod_trigger.hpp"

#include <gtest/gtest.h>

#include <cerrno>
#include <deque>
#include <map>
#include <mutex>
#include <system_error>
#include <thread>

namespace gp = psfcam::drivers::gpiod;
namespace drv = psfcam::drivers;

namespace {

struct ChipState {
  std::mutex m;
  std::map<unsigned, bool> outputs, active_low;
  std::deque<gp::GpioEdge> strobe;  // edges queued for the input line
  std::int64_t loop_delay_ns = 50'000;
  bool gone = false;
  int requests = 0;
};

class FakeChip : public gp::GpioChip {
 public:
  explicit FakeChip(std::shared_ptr<ChipState> s) : s_(std::move(s)) {}
  void open(const std::string& chip) override {
    if (chip != "gpiochip0") throw std::system_error(ENOENT, std::generic_category(), "no chip " + chip);
  }
  void close() override {}
  std::string label() const override { return "fake"; }
  void request_output(unsigned offset, const std::string&, bool active_low) override {
    std::lock_guard lk(s_->m);
    ++s_->requests;
    s_->outputs[offset] = false;
    s_->active_low[offset] = active_low;
  }
  void request_edges(unsigned, const std::string&, bool) override {
    std::lock_guard lk(s_->m);
    ++s_->requests;
  }
  void set_value(unsigned offset, bool active) override {
    std::lock_guard lk(s_->m);
    if (s_->gone) throw std::system_error(ENODEV, std::generic_category(), "chip removed");
    const bool was = s_->outputs[offset];
    s_->outputs[offset] = active;
    if (offset == 17 && active != was)
      s_->strobe.push_back({active, drv::monotonic_ns() + s_->loop_delay_ns});
  }
  std::optional<gp::GpioEdge> wait_edge(unsigned, std::chrono::nanoseconds timeout) override {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (std::chrono::steady_clock::now() < deadline) {
      {
        std::lock_guard lk(s_->m);
        if (!s_->strobe.empty() && s_->strobe.front().timestamp_ns <= drv::monotonic_ns()) {
          auto e = s_->strobe.front();
          s_->strobe.pop_front();
          return e;
        }
      }
      std::this_thread::sleep_for(std::chrono::microseconds(20));
    }
    return std::nullopt;
  }

 private:
  std::shared_ptr<ChipState> s_;
};

nlohmann::json rig() {
  return {{"backend", "gpiod"},
          {"chip", "gpiochip0"},
          {"lines",
           {{{"name", "exposure"}, {"offset", 17}, {"output", true}},
            {{"name", "motor_start"}, {"offset", 22}, {"output", true}, {"active_low", true}},
            {{"name", "strobe"}, {"offset", 27}, {"output", false}}}}};
}

}  // namespace

TEST(GpiodTrigger, RequestsEveryLineFromTheProfile) {
  auto state = std::make_shared<ChipState>();
  auto t = gp::make_gpiod_trigger("trigger", rig(), std::make_unique<FakeChip>(state));
  ASSERT_TRUE(t->connected());
  EXPECT_EQ(state->requests, 3);
  EXPECT_TRUE(state->active_low[22]);
  ASSERT_EQ(t->lines().size(), 3u);
  EXPECT_FALSE(t->lines()[2].output);
}

TEST(GpiodTrigger, PulseReturnsLeadingEdgeAndHoldsTheWidth) {
  auto state = std::make_shared<ChipState>();
  auto t = gp::make_gpiod_trigger("trigger", rig(), std::make_unique<FakeChip>(state));
  const std::int64_t before = drv::monotonic_ns();
  const std::int64_t lead = t->pulse("exposure", std::chrono::microseconds(500));
  const std::int64_t after = drv::monotonic_ns();
  EXPECT_GE(lead, before);
  EXPECT_GE(after - lead, 500'000);  // the line stayed active at least the width
  EXPECT_FALSE(state->outputs[17]);  // and is inactive again
  // The achieved width is measured; it never falls short.
  EXPECT_GE(t->describe()["counters"]["last_pulse_width_us"].get<double>(), 500.0);
}

TEST(GpiodTrigger, MeasuresTriggerToStrobeLatency) {
  auto state = std::make_shared<ChipState>();
  state->loop_delay_ns = 300'000;
  auto t = gp::make_gpiod_trigger("trigger", rig(), std::make_unique<FakeChip>(state));
  const auto s = psfcam::drivers::measure_trigger_latency(
      *t, "exposure", "strobe", 8, std::chrono::microseconds(100), std::chrono::milliseconds(20));
  EXPECT_EQ(s.pulses, 8);
  EXPECT_EQ(s.observed, 8);
  // The fake stamps the strobe 300 µs after its set_value ran; the leading-edge estimate is the
  // midpoint of that call, so each latency is 300 µs ± half the call's duration — a few µs, but
  // up to tens of µs under ASan on a loaded 2-core machine, hence ±60 µs.
  EXPECT_NEAR(s.mean_us, 300.0, 60.0);
  EXPECT_GE(s.min_us, 240.0);
  EXPECT_LE(s.min_us, s.max_us);
}

TEST(GpiodTrigger, WrongDirectionAndUnknownLinesAreInvalid) {
  auto state = std::make_shared<ChipState>();
  auto t = gp::make_gpiod_trigger("trigger", rig(), std::make_unique<FakeChip>(state));
  EXPECT_THROW(t->pulse("strobe", std::chrono::microseconds(10)), drv::DeviceError);
  EXPECT_THROW(t->wait_edge("exposure", std::chrono::milliseconds(1)), drv::DeviceError);
  try {
    t->set_level("flash", true);
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "line");
  }
  auto bad = rig();
  bad["lines"][1]["offset"] = 17;
  EXPECT_THROW(gp::make_gpiod_trigger("trigger", bad, std::make_unique<FakeChip>(state)), drv::DeviceError);
}

TEST(GpiodTrigger, RemovedChipIsLostAndConnectRecovers) {
  auto state = std::make_shared<ChipState>();
  auto t = gp::make_gpiod_trigger("trigger", rig(), std::make_unique<FakeChip>(state));
  state->gone = true;
  try {
    t->pulse("exposure", std::chrono::microseconds(10));
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::lost);
  }
  EXPECT_FALSE(t->connected());
  state->gone = false;
  t->connect();
  EXPECT_NO_THROW(t->pulse("exposure", std::chrono::microseconds(10)));
}
