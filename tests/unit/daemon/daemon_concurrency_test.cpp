// Daemon::handle from many threads at once, as the server's io threads and the request pool call
// it. The assertions hold in any build; under ThreadSanitizer (make test-tsan) a data race between
// the callers also fails the run.
#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/daemon.hpp"

using namespace psfcam;
using nlohmann::json;
namespace fs = std::filesystem;

namespace {

struct TempDir {
  fs::path path = fs::temp_directory_path() / ("psfcam-concurrency-" + std::to_string(::getpid()));
  TempDir() { fs::create_directories(path); }
  ~TempDir() { fs::remove_all(path); }
};

config::DaemonConfig small_config(const fs::path& dir) {
  json rig = json::parse(std::ifstream(fs::path(PSFCAM_SOURCE_DIR) / "config/rigs/sim-voicecoil.json"));
  rig["optics"]["width"] = 64;
  rig["optics"]["height"] = 64;
  rig["devices"]["aperture"] = {{"backend", "mock"}, {"switch_latency_ms", 1}, {"max_rate_hz", 1000}};
  return config::parse_daemon_config(
      json{{"data_dir", (dir / "data").string()}, {"socket", (dir / "s.sock").string()}, {"rig", rig}}.dump(),
      dir / "psfcamd.json");
}

std::string request(int id, const std::string& method, const json& params) {
  return json{{"jsonrpc", "2.0"}, {"id", id}, {"method", method}, {"params", params}}.dump();
}

}  // namespace

// Status readers, device commands and the server's client count written from two threads: every
// request gets its own reply (its id, a result or a named error), and the count last written is
// the one system.status reports.
TEST(DaemonConcurrency, CallersOnManyThreadsEachGetTheirOwnReply) {
  TempDir dir;
  daemon::Daemon d(small_config(dir.path));
  d.start();
  const std::vector<std::pair<std::string, json>> calls = {
      {"system.status", json::object()},
      {"device.set", {{"name", "camera"}, {"settings", {{"gain_db", 1}}}}},
      {"aperture.select", {{"slot", 0}}},
      {"device.get", {{"name", "focus"}}},
      {"job.list", json::object()},
  };
  constexpr int kThreads = 6, kRounds = 20;
  std::atomic<int> answered{0}, wrong{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t)
    threads.emplace_back([&, t] {
      daemon::ClientInfo client;
      client.id = static_cast<std::uint64_t>(t + 1);
      for (int r = 0; r < kRounds; ++r) {
        const int id = t * 1000 + r;
        const auto& [method, params] = calls[static_cast<std::size_t>(r) % calls.size()];
        const json reply = json::parse(d.handle(request(id, method, params), client));
        if (reply.value("id", -1) != id || !(reply.contains("result") || reply.contains("error"))) ++wrong;
        ++answered;
      }
    });
  // The server's accept and close handlers run on its two io threads.
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {
      for (int n = 0; n < 200; ++n) d.set_clients(static_cast<std::size_t>(t * 200 + n));
    });
  for (auto& th : threads) th.join();
  EXPECT_EQ(answered.load(), kThreads * kRounds);
  EXPECT_EQ(wrong.load(), 0);
  d.set_clients(3);
  daemon::ClientInfo client;
  const json status = json::parse(d.handle(request(1, "system.status", json::object()), client));
  EXPECT_EQ(status["result"]["clients"], 3) << status.dump();
  EXPECT_EQ(status["result"]["state"], "idle") << status.dump();
  d.stop();
}
