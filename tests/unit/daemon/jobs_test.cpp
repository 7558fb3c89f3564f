#include "psfcam/daemon/jobs.hpp"

#include <gtest/gtest.h>

#include <chrono>
#include <condition_variable>
#include <mutex>
#include <thread>

#include "psfcam/daemon/daemon.hpp"

using namespace psfcam;
using nlohmann::json;
using namespace std::chrono_literals;

namespace {

// A latch the job's worker waits on, so a test decides when the job may end (bounded waits).
struct Gate {
  std::mutex m;
  std::condition_variable cv;
  bool open = false;
  void release() {
    {
      std::lock_guard lk(m);
      open = true;
    }
    cv.notify_all();
  }
  void wait() {
    std::unique_lock lk(m);
    cv.wait_for(lk, 30s, [&] { return open; });
  }
};

}  // namespace

// capture.start replies with the session the capture job names: the wait ends when the worker
// sets it, while the job is still running (not when the job ends, not at the timeout).
TEST(Jobs, WaitForSessionReturnsOnceTheWorkerNamesTheSession) {
  daemon::Jobs jobs(4, daemon::job_failure);
  Gate gate;
  auto job = jobs.submit("capture", "capture", [&](daemon::Job& j) {
    std::this_thread::sleep_for(100ms);  // the caller is waiting by then (a wait that returned early fails)
    jobs.set_session(j, "20260101-000000-sweep-0001");
    gate.wait();
    return json::object();
  });
  const auto start = std::chrono::steady_clock::now();
  const json snap = jobs.wait_for_session(*job, 30s);
  const auto waited = std::chrono::steady_clock::now() - start;
  EXPECT_EQ(snap["session"], "20260101-000000-sweep-0001") << snap.dump();
  EXPECT_EQ(snap["state"], "running") << snap.dump();
  EXPECT_LT(waited, 25s);
  gate.release();
  jobs.stop();
}

// A job that ends before it names a session ends the wait too (its state says why).
TEST(Jobs, WaitForSessionReturnsWhenTheJobEndsWithoutASession) {
  daemon::Jobs jobs(4, daemon::job_failure);
  auto job = jobs.submit("capture", "capture", [](daemon::Job&) -> json {
    throw daemon::CaptureError(daemon::CaptureError::Kind::invalid_params, "params", "no");
  });
  const auto start = std::chrono::steady_clock::now();
  const json snap = jobs.wait_for_session(*job, 30s);
  EXPECT_LT(std::chrono::steady_clock::now() - start, 25s);
  EXPECT_TRUE(snap["session"].is_null()) << snap.dump();
  EXPECT_EQ(snap["state"], "failed") << snap.dump();
  jobs.stop();
}

// A job still queued and unnamed when the timeout passes: the wait gives up and says so.
TEST(Jobs, WaitForSessionGivesUpAfterItsTimeout) {
  daemon::Jobs jobs(4, daemon::job_failure);
  Gate gate;
  auto job = jobs.submit("capture", "capture", [&](daemon::Job&) {
    gate.wait();
    return json::object();
  });
  const json snap = jobs.wait_for_session(*job, 50ms);
  EXPECT_TRUE(snap["session"].is_null()) << snap.dump();
  EXPECT_NE(snap["state"], "done") << snap.dump();
  gate.release();
  jobs.stop();
}
