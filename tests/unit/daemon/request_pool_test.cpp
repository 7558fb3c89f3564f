#include "psfcam/daemon/request_pool.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <filesystem>
#include <future>
#include <mutex>
#include <thread>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/daemon.hpp"

using namespace psfcam;
using nlohmann::json;
namespace fs = std::filesystem;
using namespace std::chrono_literals;

TEST(RequestPool, RunsWorkOnItsOwnThreadsAndRefusesAfterStop) {
  daemon::RequestPool pool(2);
  std::promise<std::thread::id> ran;
  pool.post([&] { ran.set_value(std::this_thread::get_id()); }, [] {});
  auto f = ran.get_future();
  ASSERT_EQ(f.wait_for(10s), std::future_status::ready);
  EXPECT_NE(f.get(), std::this_thread::get_id());
  pool.stop();
  bool refused = false, worked = false;
  pool.post([&] { worked = true; }, [&] { refused = true; });
  EXPECT_TRUE(refused);
  EXPECT_FALSE(worked);
}

namespace {

struct TempDir {
  fs::path path = fs::temp_directory_path() / ("psfcam-pool-" + std::to_string(::getpid()));
  TempDir() { fs::create_directories(path); }
  ~TempDir() { fs::remove_all(path); }
};

std::string request(const std::string& method, const json& params) {
  return json{{"jsonrpc", "2.0"}, {"id", 1}, {"method", method}, {"params", params}}.dump();
}

}  // namespace

// A file request holds a request-pool thread, never the caller's (a socket thread): here both pool
// threads are held inside their replies while system.status is answered on the caller's thread.
TEST(DaemonRequests, SystemStatusIsAnsweredWhileTwoSessionReadsAreInProgress) {
  TempDir dir;
  auto cfg = config::parse_daemon_config(
      json{{"data_dir", (dir.path / "data").string()},
           {"socket", (dir.path / "s.sock").string()},
           {"rig", (fs::path(PSFCAM_SOURCE_DIR) / "config/rigs/sim-voicecoil.json").string()}}
          .dump(),
      dir.path / "psfcamd.json");
  daemon::Daemon d(cfg);
  d.start();
  daemon::ClientInfo client;
  std::mutex m;
  std::condition_variable cv;
  bool release = false;
  int held = 0;
  std::atomic<int> on_caller{0}, answered{0};
  const auto me = std::this_thread::get_id();
  for (int i = 0; i < 2; ++i)
    d.handle(request("session.read", {{"session", "20260101-000000-sweep-0001"}, {"file", "frames.tif"}}),
             client, [&](std::string reply) {
               if (std::this_thread::get_id() == me) ++on_caller;
               EXPECT_NE(reply.find("not_found"), std::string::npos) << reply;
               std::unique_lock lk(m);
               ++held;
               cv.notify_all();
               cv.wait_for(lk, 10s, [&] { return release; });  // bounded: a caller-thread reply must not hang
               ++answered;
             });
  {
    std::unique_lock lk(m);
    ASSERT_TRUE(cv.wait_for(lk, 10s, [&] { return held == 2; }));
  }
  EXPECT_EQ(on_caller.load(), 0) << "session.read was answered on the caller's thread";
  const std::string status = d.handle(request("system.status", json::object()), client);
  EXPECT_NE(status.find("\"state\":\"idle\""), std::string::npos) << status;
  EXPECT_EQ(answered.load(), 0) << "the reads finished before system.status was answered";
  {
    std::lock_guard lk(m);
    release = true;
  }
  cv.notify_all();
  d.stop();
  EXPECT_EQ(answered.load(), 2);
}
