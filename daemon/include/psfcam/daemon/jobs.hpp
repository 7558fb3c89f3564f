#pragma once
// Jobs: long work (captures, pipeline runs, aperture optimisation) runs on worker lanes and is
// reported through job.status and events. Two lanes: "capture" (one capture at a time, nothing
// queued behind it: a second capture.start is `busy`) and "compute" (pipeline and aperture jobs,
// bounded by max_queued_jobs).

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <exception>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>
#include <vector>

#include "psfcam/daemon/errors.hpp"

namespace psfcam::daemon {

enum class JobState { queued, running, done, failed, cancelled };
const char* to_string(JobState s);

struct Job {
  std::string id;
  std::string kind;  // "capture", "pipeline", "aperture.optimize"
  std::string lane;  // "capture" or "compute"
  std::atomic<bool> cancel{false};
  // Filled by the worker; read under Jobs' lock via snapshot().
  JobState state = JobState::queued;
  double progress = 0.0;
  std::string stage;
  std::string session;
  nlohmann::json result;
  nlohmann::json error;  // {code, message, data}
  double created_s = 0, started_s = 0, finished_s = 0;
  std::function<nlohmann::json(Job&)> work;
};

// How a job that threw is recorded: its error {code, message, data} for job.status and the done
// event, and whether it ends `cancelled` rather than `failed`. The daemon says (it owns the error
// codes of the wire); Jobs only stores what it is given.
struct JobFailure {
  nlohmann::json error;
  bool cancelled = false;
};

class Jobs {
 public:
  using DoneListener = std::function<void(const nlohmann::json& snapshot)>;
  using FailureRecorder = std::function<JobFailure(const std::exception& e)>;
  Jobs(std::size_t max_queued, FailureRecorder record_failure, DoneListener on_done = {});
  ~Jobs();
  void stop();  // cancels everything and joins the workers

  // Throws CaptureError: busy for a second capture, limit_exceeded when the queue is full,
  // invalid_state once stopping.
  std::shared_ptr<Job> submit(const std::string& kind, const std::string& lane,
                              std::function<nlohmann::json(Job&)> work, const std::string& session = {});
  nlohmann::json status(const std::string& id) const;  // throws CaptureError(not_found)
  nlohmann::json list() const;
  bool cancel(const std::string& id);  // throws CaptureError(not_found)
  std::shared_ptr<Job> running_capture() const;
  bool capture_busy() const;
  // Progress update from a worker (thread-safe).
  void update(Job& job, double progress, const std::string& stage);
  void set_session(Job& job, const std::string& session);
  nlohmann::json snapshot(const Job& job) const;
  // The job's snapshot once it has a session or has ended, or when `timeout` passes first.
  nlohmann::json wait_for_session(const Job& job, std::chrono::milliseconds timeout) const;

 private:
  struct Lane {
    std::deque<std::shared_ptr<Job>> queue;
    std::shared_ptr<Job> running;
    std::thread worker;
  };
  void run_lane(const std::string& name);
  void release_if_alone(const std::string& name);
  nlohmann::json snapshot_locked(const Job& job) const;

  mutable std::mutex m_;
  std::condition_variable cv_;               // a job was queued or cancelled, or the lanes stop
  mutable std::condition_variable seen_cv_;  // a job got its session or ended
  std::map<std::string, Lane> lanes_;
  std::map<std::string, std::shared_ptr<Job>> jobs_;
  std::deque<std::string> finished_order_;
  std::size_t max_queued_;
  std::uint64_t next_id_ = 1;
  bool stopping_ = false;
  FailureRecorder record_failure_;
  DoneListener on_done_;
};

double now_s();

}  // namespace psfcam::daemon
