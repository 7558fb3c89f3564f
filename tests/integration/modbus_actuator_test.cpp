// Modbus focus actuator against an independent Modbus TCP controller simulation (pymodbus server,
// tests/integration/modbus_controller_sim.py) on a free loopback port: a sweep with readback,
// a timeout, an exception response, a controller fault, a dropped connection and reconnection.
#include "psfcam/drivers/modbus/modbus_actuator.hpp"

#include <gtest/gtest.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <thread>
#include <vector>

using namespace std::chrono_literals;
namespace drv = psfcam::drivers;
namespace mb = psfcam::drivers::modbus;

namespace {

int free_tcp_port() {
  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  a.sin_port = 0;
  bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t len = sizeof a;
  getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  close(fd);
  return ntohs(a.sin_port);
}

// The controller simulation as a child process; waits (bounded) for its READY line.
class ControllerSim {
 public:
  ControllerSim() : port_(free_tcp_port()) {
    int out[2];
    if (pipe(out) != 0) throw std::runtime_error("pipe");
    pid_ = fork();
    if (pid_ == 0) {
      dup2(out[1], STDOUT_FILENO);
      close(out[0]);
      const std::string port = std::to_string(port_);
      execl(PSFCAM_PYTHON3, PSFCAM_PYTHON3, MODBUS_SIM_SCRIPT, "--port", port.c_str(),
            static_cast<char*>(nullptr));
      _exit(127);
    }
    close(out[1]);
    std::string line;
    pollfd p{out[0], POLLIN, 0};
    const auto deadline = std::chrono::steady_clock::now() + 10s;
    while (line.find("READY") == std::string::npos && std::chrono::steady_clock::now() < deadline) {
      if (poll(&p, 1, 100) > 0) {
        char buf[128];
        const ssize_t n = read(out[0], buf, sizeof buf);
        if (n <= 0) break;
        line.append(buf, static_cast<std::size_t>(n));
      }
    }
    // Keep the pipe open: the simulation must not see a broken stdout.
    out_fd_ = out[0];
    ready_ = line.find("READY") != std::string::npos;
  }
  ~ControllerSim() {
    close(out_fd_);
    if (pid_ <= 0) return;
    ::kill(pid_, SIGTERM);
    for (int i = 0; i < 50; ++i) {
      if (waitpid(pid_, nullptr, WNOHANG) == pid_) return;
      std::this_thread::sleep_for(20ms);
    }
    ::kill(pid_, SIGKILL);
    waitpid(pid_, nullptr, 0);
  }
  ControllerSim(const ControllerSim&) = delete;
  ControllerSim& operator=(const ControllerSim&) = delete;
  bool ready() const { return ready_; }
  int port() const { return port_; }

  // Writes the simulation's test-control register from a separate client.
  void poke(std::uint16_t value, int timeout_ms = 200) const {
    auto link =
        mb::make_libmodbus_link("poke", {{"host", "127.0.0.1"}, {"port", port_}, {"timeout_ms", timeout_ms}});
    link->open();
    try {
      link->write(90, 1, &value);
    } catch (const mb::LinkError&) {
      // A stall or a drop answers late or never: that is the point of the poke.
    }
  }

 private:
  int port_;
  pid_t pid_ = -1;
  int out_fd_ = -1;
  bool ready_ = false;
};

// The register map of the simulation (the driver's defaults), travel 0–2 mm, 1 count = 1 µm.
nlohmann::json actuator_cfg(int port) {
  return {{"backend", "modbus"},
          {"transport", "tcp"},
          {"host", "127.0.0.1"},
          {"port", port},
          {"unit_id", 1},
          {"timeout_ms", 150},
          {"poll_ms", 3},
          {"min_mm", 0.0},
          {"max_mm", 2.0},
          {"max_speed_mm_s", 20.0},
          {"max_accel_mm_s2", 500.0},
          {"park_mm", 0.0},
          {"scale",
           {{"position_counts_per_mm", 1000},
            {"velocity_counts_per_mm_s", 1000},
            {"accel_counts_per_mm_s2", 1000}}}};
}

}  // namespace

TEST(ModbusController, SweepsAtConstantSpeedWithReadbackDuringTheMove) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto focus = mb::make_modbus_focus_actuator("focus", actuator_cfg(sim.port()));
  ASSERT_TRUE(focus->connected()) << focus->describe().dump();
  const double speed = 10.0;
  focus->move_to(2.0, speed);
  std::vector<drv::PositionSample> samples;
  const auto deadline = std::chrono::steady_clock::now() + 3s;
  for (;;) {
    samples.push_back(focus->position());
    if (!samples.back().moving && samples.size() > 3) break;
    ASSERT_LT(std::chrono::steady_clock::now(), deadline) << "move did not end";
    std::this_thread::sleep_for(3ms);
  }
  ASSERT_GT(samples.size(), 20u);
  for (std::size_t i = 1; i < samples.size(); ++i) {
    EXPECT_GE(samples[i].position_mm, samples[i - 1].position_mm - 1e-9);
    EXPECT_GT(samples[i].host_monotonic_ns, samples[i - 1].host_monotonic_ns);
  }
  // Ends on target within one count (1 µm) — the simulation snaps onto the target. Status and
  // position are separate reads, so the sample on which `moving` clears can hold the position from
  // one tick before; the readback after it is on target.
  EXPECT_NEAR(focus->position().position_mm, 2.0, 0.001);
  // Cruise speed from the readback between 0.5 and 1.5 mm (accelerating takes 0.1 mm at 500 mm/s²):
  // a least-squares slope; ±10 % allows for the 1 ms simulation tick and readback timestamp jitter.
  double st = 0, sp = 0, stt = 0, stp = 0;
  int n = 0;
  for (const auto& s : samples) {
    if (s.position_mm < 0.5 || s.position_mm > 1.5) continue;
    const double t = static_cast<double>(s.host_monotonic_ns - samples.front().host_monotonic_ns) * 1e-9;
    st += t, sp += s.position_mm, stt += t * t, stp += t * s.position_mm, ++n;
  }
  ASSERT_GE(n, 10);
  const double slope = (n * stp - st * sp) / (n * stt - st * st);
  EXPECT_NEAR(slope, speed, 0.1 * speed);
  std::printf("cruise speed from %d readbacks: %.3f mm/s (commanded %.1f); %zu samples over the move\n", n,
              slope, speed, samples.size());
  EXPECT_NO_THROW(focus->wait_idle(500ms));
  focus->park();
  EXPECT_NEAR(focus->position().position_mm, 0.0, 0.001);
  const auto d = focus->describe();
  EXPECT_EQ(d["backend"], "modbus");
  EXPECT_EQ(d["counters"]["moves"], 2);
  EXPECT_GT(d["counters"]["readbacks"].get<int>(), 20);
}

TEST(ModbusController, RejectsMovesOutsideTravelOrSpeed) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto focus = mb::make_modbus_focus_actuator("focus", actuator_cfg(sim.port()));
  try {
    focus->move_to(2.5, 1.0);
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "target_mm");
  }
  try {
    focus->set({{"target_mm", 1.0}, {"speed_mm_s", 50.0}});
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.field(), "speed_mm_s");
  }
  EXPECT_EQ(focus->describe()["counters"]["moves"], 0);
}

TEST(ModbusController, StalledControllerGivesTimeoutAndThenRecovers) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto focus = mb::make_modbus_focus_actuator("focus", actuator_cfg(sim.port()));
  ASSERT_TRUE(focus->connected());
  std::thread stall([&] { sim.poke(3); });  // the simulation stops answering for 1 s
  std::this_thread::sleep_for(100ms);
  const auto t0 = std::chrono::steady_clock::now();
  try {
    (void)focus->position();
    FAIL() << "read answered during the stall";
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::timeout) << e.what();
  }
  // Bounded by the configured 150 ms response timeout (plus scheduling slack).
  EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count(), 0.6);
  stall.join();
  std::this_thread::sleep_for(1200ms);
  EXPECT_NO_THROW((void)focus->position());
  EXPECT_TRUE(focus->connected());
  EXPECT_EQ(focus->describe()["counters"]["timeouts"], 1);
}

TEST(ModbusController, UnansweredUnitIdTimesOutOnConnect) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto cfg = actuator_cfg(sim.port());
  cfg["unit_id"] = 7;  // the simulation answers unit 1 only
  auto focus = mb::make_modbus_focus_actuator("focus", cfg);
  EXPECT_FALSE(focus->connected());
  try {
    focus->connect();
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::timeout) << e.what();
  }
}

TEST(ModbusController, ExceptionResponseNamesTheRegisterAndTheException) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto cfg = actuator_cfg(sim.port());
  cfg["registers"] = {
      {"actual_position", {{"address", 200}, {"type", "int32"}}}};  // beyond the 100 registers
  auto focus = mb::make_modbus_focus_actuator("focus", cfg);
  ASSERT_TRUE(focus->connected());
  try {
    (void)focus->position();
    FAIL();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::io);
    const std::string what = e.what();
    EXPECT_NE(what.find("at 200"), std::string::npos) << what;
    EXPECT_NE(what.find("illegal data address"), std::string::npos) << what;
  }
  EXPECT_TRUE(focus->connected());  // an exception is an answer: the link is fine
  EXPECT_EQ(focus->describe()["counters"]["exceptions"], 1);
}

TEST(ModbusController, ControllerFaultIsReportedWithItsCode) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto focus = mb::make_modbus_focus_actuator("focus", actuator_cfg(sim.port()));
  focus->move_to(1.0, 1.0);
  sim.poke(2);  // fault code 7
  try {
    focus->wait_idle(2000ms);
    FAIL() << "no fault reported: " << focus->describe().dump();
  } catch (const drv::DeviceError& e) {
    EXPECT_EQ(e.kind(), drv::ErrorKind::io);
    EXPECT_NE(std::string(e.what()).find("fault code 7"), std::string::npos) << e.what();
  }
  EXPECT_EQ(focus->describe()["last_fault_code"], 7);
}

TEST(ModbusController, DroppedConnectionIsLostStopsTheActuatorAndReconnects) {
  ControllerSim sim;
  ASSERT_TRUE(sim.ready());
  auto focus = mb::make_modbus_focus_actuator("focus", actuator_cfg(sim.port()));
  focus->move_to(2.0, 1.0);  // a slow move: 2 s
  std::this_thread::sleep_for(150ms);
  ASSERT_TRUE(focus->position().moving);
  sim.poke(1);  // the simulation closes every client connection; the controller keeps moving
  std::this_thread::sleep_for(50ms);
  bool lost = false;
  for (int i = 0; i < 5 && !lost; ++i) {
    try {
      (void)focus->position();
    } catch (const drv::DeviceError& e) {
      lost = e.kind() == drv::ErrorKind::lost;
    }
  }
  ASSERT_TRUE(lost);
  EXPECT_FALSE(focus->connected());
  EXPECT_EQ(focus->describe()["counters"]["stops_on_loss"], 1);
  focus->connect();
  const auto a = focus->position();
  std::this_thread::sleep_for(100ms);
  const auto b = focus->position();
  EXPECT_FALSE(b.moving);
  EXPECT_NEAR(a.position_mm, b.position_mm, 1e-9);  // stopped, not drifting
  EXPECT_LT(b.position_mm, 1.0);                    // stopped early, not run on to the target
  EXPECT_EQ(focus->describe()["counters"]["reconnects"], 1);
}
