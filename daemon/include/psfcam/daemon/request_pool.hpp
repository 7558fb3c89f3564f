#pragma once
// Worker threads for the requests whose work reads client-named files (session.read,
// pipeline.refocus, aperture.evaluate): the socket threads hand the work here and go on serving
// other connections; the reply is sent when the work is done. Separate from the job lanes, so a
// read never waits behind a pipeline run. Its queue is bounded by the connections: each has at
// most one such request in flight (the server reads its next line once it is answered).

#include <condition_variable>
#include <deque>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

namespace psfcam::daemon {

class RequestPool {
 public:
  explicit RequestPool(int threads);
  ~RequestPool();
  RequestPool(const RequestPool&) = delete;
  RequestPool& operator=(const RequestPool&) = delete;

  // Runs `work` on a worker; after stop(), runs `refused` on the caller's thread instead.
  void post(std::function<void()> work, const std::function<void()>& refused);
  // Lets the running work finish, drops what is queued (running its `refused`) and joins.
  void stop();

 private:
  struct Task {
    std::function<void()> work, refused;
  };
  void run();

  std::mutex m_;
  std::condition_variable cv_;
  std::deque<Task> queue_;
  std::vector<std::thread> threads_;
  bool stopping_ = false;
};

}  // namespace psfcam::daemon
