// Modbus actuator: register-map parsing, word encoding, and the error handling through a fake link.
#include <gtest/gtest.h>

#include <cerrno>
#include <map>

#include "psfcam/drivers/modbus/modbus_actuator.hpp"

namespace mb = psfcam::drivers::modbus;
namespace drv = psfcam::drivers;

TEST(ModbusRegisterMap, DefaultsAndOverrides) {
  const auto m = mb::parse_register_map(
      "focus", {{"registers",
                 {{"actual_position", {{"address", 20}, {"type", "float32"}, {"table", "input"}}},
                  {"fault_code", nullptr}}},
                {"word_order", "low_first"},
                {"scale", {{"position_counts_per_mm", 10000}}}});
  EXPECT_EQ(m.target_position.address, 0);
  EXPECT_EQ(m.actual_position.address, 20);
  EXPECT_EQ(m.actual_position.type, mb::RegisterType::f32);
  EXPECT_EQ(m.actual_position.table, mb::RegisterTable::input);
  EXPECT_FALSE(m.fault_code.present());
  EXPECT_EQ(m.word_order, mb::WordOrder::low_first);
  EXPECT_DOUBLE_EQ(m.position_counts_per_mm, 10000);
}

TEST(ModbusRegisterMap, RejectsUnknownRegistersAndWrittenInputRegisters) {
  try {
    mb::parse_register_map("focus", {{"registers", {{"speed", {{"address", 1}}}}}});
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "registers.speed");
  }
  EXPECT_THROW(
      mb::parse_register_map("focus", {{"registers", {{"command", {{"address", 1}, {"table", "input"}}}}}}),
      drv::DeviceError);
  EXPECT_THROW(mb::parse_register_map("focus", {{"registers", {{"target_position", nullptr}}}}),
               drv::DeviceError);
}

TEST(ModbusEncoding, SignedThirtyTwoBitRoundTripsInBothWordOrders) {
  const mb::RegisterSpec spec{0, mb::RegisterType::i32};
  for (auto order : {mb::WordOrder::high_first, mb::WordOrder::low_first}) {
    const auto w = mb::encode_register(-123456, spec, order);
    ASSERT_EQ(w.size(), 2u);
    EXPECT_DOUBLE_EQ(mb::decode_register(w.data(), spec, order), -123456);
  }
  const auto hi = mb::encode_register(0x12345678, {0, mb::RegisterType::u32}, mb::WordOrder::high_first);
  EXPECT_EQ(hi[0], 0x1234);
  EXPECT_EQ(hi[1], 0x5678);
  const auto f = mb::encode_register(1.5, {0, mb::RegisterType::f32}, mb::WordOrder::high_first);
  EXPECT_FLOAT_EQ(static_cast<float>(
                      mb::decode_register(f.data(), {0, mb::RegisterType::f32}, mb::WordOrder::high_first)),
                  1.5f);
}

namespace {

// A controller that never moves, with failures on demand.
class FakeLink : public mb::ModbusLink {
 public:
  std::map<int, std::uint16_t> regs;
  int fail_errno = 0;
  int opens = 0;
  bool open_ = false;
  void open() override {
    ++opens;
    open_ = true;
  }
  void close() override { open_ = false; }
  bool is_open() const override { return open_; }
  void read(mb::RegisterTable, int address, int count, std::uint16_t* out) override {
    maybe_fail();
    for (int i = 0; i < count; ++i) out[i] = regs[address + i];
  }
  void write(int address, int count, const std::uint16_t* values) override {
    maybe_fail();
    for (int i = 0; i < count; ++i) regs[address + i] = values[i];
  }
  std::string describe_endpoint() const override { return "fake"; }

 private:
  void maybe_fail() {
    if (fail_errno) throw mb::LinkError(fail_errno, "injected");
  }
};

}  // namespace

TEST(ModbusActuator, WritesScaledTargetVelocityAndStartCommand) {
  auto link = std::make_unique<FakeLink>();
  FakeLink* l = link.get();
  auto a =
      mb::make_modbus_focus_actuator("focus", {{"max_mm", 2.0}, {"max_speed_mm_s", 20.0}}, std::move(link));
  ASSERT_TRUE(a->connected());
  EXPECT_EQ(l->regs[6], 2);  // connect() sends stop first
  a->move_to(1.25, 5.0);
  EXPECT_EQ((l->regs[0] << 16) | l->regs[1], 1250);  // 1000 counts/mm
  EXPECT_EQ((l->regs[2] << 16) | l->regs[3], 5000);
  EXPECT_EQ(l->regs[6], 1);
}

TEST(ModbusActuator, ConsecutiveTimeoutsBecomeLostAndTheActuatorIsStopped) {
  auto link = std::make_unique<FakeLink>();
  FakeLink* l = link.get();
  auto a = mb::make_modbus_focus_actuator("focus", {{"lost_after_timeouts", 2}}, std::move(link));
  l->regs[6] = 1;
  l->fail_errno = ETIMEDOUT;
  try {
    (void)a->position();
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::timeout);
  }
  EXPECT_TRUE(a->connected());
  // The second timeout in a row: lost. The fake link answers again for the stop attempt.
  try {
    (void)a->position();
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::lost);
  }
  EXPECT_FALSE(a->connected());
  l->fail_errno = 0;
  a->connect();
  EXPECT_EQ(l->regs[6], 2);
  EXPECT_EQ(a->describe()["counters"]["reconnects"], 1);
}

TEST(ModbusActuator, LinkErrorClassification) {
  EXPECT_EQ(mb::classify_link_error(ETIMEDOUT), drv::ErrorKind::timeout);
  EXPECT_EQ(mb::classify_link_error(ECONNRESET), drv::ErrorKind::lost);
  EXPECT_EQ(mb::classify_link_error(EPIPE), drv::ErrorKind::lost);
}
