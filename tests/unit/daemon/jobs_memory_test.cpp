#include <gtest/gtest.h>

#include <chrono>
#include <condition_variable>
#include <mutex>
#include <opencv2/core.hpp>

#include "psfcam/daemon/daemon.hpp"
#include "psfcam/daemon/jobs.hpp"
#include "psfcam/pipeline/allocator.hpp"

namespace psfcam::daemon {
namespace {

// Waits (bounded) for the listener's first snapshot.
struct DoneProbe {
  std::mutex m;
  std::condition_variable cv;
  bool done = false;
  std::size_t pooled_bytes_when_done = 0;
  std::string state;

  Jobs::DoneListener listener() {
    return [this](const nlohmann::json& snap) {
      std::lock_guard lk(m);
      pooled_bytes_when_done = pipeline::image_buffer_pool_stats().pooled_bytes;
      state = snap.value("state", "");
      done = true;
      cv.notify_all();
    };
  }
  bool wait() {
    std::unique_lock lk(m);
    return cv.wait_for(lk, std::chrono::seconds(10), [this] { return done; });
  }
};

TEST(Jobs, TheImageBuffersAJobFreedAreReturnedBeforeItIsReportedDone) {
  DoneProbe probe;
  Jobs jobs(4, job_failure, probe.listener());
  jobs.submit("pipeline", "compute", [](Job&) {
    cv::Mat frame;
    frame.allocator = pipeline::image_buffer_allocator();
    frame.create(1024, 1280, CV_32F);  // 5 MB: pooled when freed
    frame.setTo(1.0f);
    return nlohmann::json::object();
  });
  ASSERT_TRUE(probe.wait());
  EXPECT_EQ(probe.state, "done");
  EXPECT_EQ(probe.pooled_bytes_when_done, 0u);
}

}  // namespace
}  // namespace psfcam::daemon
