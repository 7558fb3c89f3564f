#include "psfcam/daemon/jobs.hpp"

#include <chrono>

#include "psfcam/pipeline/allocator.hpp"

namespace psfcam::daemon {

using Kind = CaptureError::Kind;

const char* to_string(JobState s) {
  switch (s) {
    case JobState::queued:
      return "queued";
    case JobState::running:
      return "running";
    case JobState::done:
      return "done";
    case JobState::failed:
      return "failed";
    case JobState::cancelled:
      return "cancelled";
  }
  return "unknown";
}

double now_s() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

Jobs::Jobs(std::size_t max_queued, FailureRecorder record_failure, DoneListener on_done)
    : max_queued_(max_queued), record_failure_(std::move(record_failure)), on_done_(std::move(on_done)) {
  for (const char* name : {"capture", "compute"}) {
    lanes_[name];
    lanes_[name].worker = std::thread([this, n = std::string(name)] { run_lane(n); });
  }
}

Jobs::~Jobs() { stop(); }

void Jobs::stop() {
  {
    std::lock_guard lk(m_);
    if (stopping_ && lanes_.begin()->second.worker.get_id() == std::thread::id()) return;
    stopping_ = true;
    for (auto& [id, j] : jobs_) j->cancel = true;
  }
  cv_.notify_all();
  for (auto& [name, lane] : lanes_)
    if (lane.worker.joinable()) lane.worker.join();
}

std::shared_ptr<Job> Jobs::submit(const std::string& kind, const std::string& lane,
                                  std::function<nlohmann::json(Job&)> work, const std::string& session) {
  std::lock_guard lk(m_);
  if (stopping_)
    throw CaptureError(Kind::invalid_state, "", "the daemon is shutting down", {{"state", "stopping"}});
  Lane& l = lanes_.at(lane);
  if (lane == "capture" && (l.running || !l.queue.empty()))
    throw CaptureError(Kind::busy, "",
                       "a capture is already running (job " +
                           (l.running ? l.running->id : l.queue.front()->id) +
                           "); abort it or wait for its done event",
                       {{"job", l.running ? l.running->id : l.queue.front()->id}});
  std::size_t queued = 0;
  for (const auto& [n, ln] : lanes_) queued += ln.queue.size();
  if (queued >= max_queued_)
    throw CaptureError(Kind::limit_exceeded, "",
                       "max_queued_jobs: " + std::to_string(max_queued_) + " jobs are already queued",
                       {{"limit", "max_queued_jobs"}, {"value", max_queued_}});
  auto job = std::make_shared<Job>();
  job->id = "job-" + std::to_string(next_id_++);
  job->kind = kind;
  job->lane = lane;
  job->session = session;
  job->created_s = now_s();
  job->work = std::move(work);
  jobs_[job->id] = job;
  l.queue.push_back(job);
  cv_.notify_all();
  return job;
}

void Jobs::run_lane(const std::string& name) {
  for (;;) {
    std::shared_ptr<Job> job;
    {
      std::unique_lock lk(m_);
      Lane& l = lanes_.at(name);
      cv_.wait(lk, [&] { return stopping_ || !l.queue.empty(); });
      if (l.queue.empty()) return;  // stopping with nothing queued
      job = l.queue.front();
      l.queue.pop_front();
      if (job->cancel) {
        job->state = JobState::cancelled;
        job->finished_s = now_s();
        seen_cv_.notify_all();
      } else {
        job->state = JobState::running;
        job->started_s = now_s();
        l.running = job;
      }
    }
    if (job->state == JobState::running) {
      nlohmann::json result, error;
      JobState final_state = JobState::done;
      try {
        result = job->work(*job);
        if (job->cancel) final_state = JobState::cancelled;
      } catch (const std::exception& e) {
        JobFailure failure = record_failure_(e);
        final_state = failure.cancelled ? JobState::cancelled : JobState::failed;
        error = std::move(failure.error);
      }
      release_if_alone(name);
      std::lock_guard lk(m_);
      job->state = final_state;
      job->result = result;
      job->error = error;
      job->finished_s = now_s();
      if (final_state == JobState::done) job->progress = 1.0;
      lanes_.at(name).running.reset();
      seen_cv_.notify_all();
    }
    nlohmann::json snap;
    {
      std::lock_guard lk(m_);
      finished_order_.push_back(job->id);
      while (finished_order_.size() > 100) {
        jobs_.erase(finished_order_.front());
        finished_order_.pop_front();
      }
      snap = snapshot_locked(*job);
    }
    if (on_done_) on_done_(snap);
    {
      // stopping_ is written by stop() under m_: read it under m_ too (TSan saw the race).
      std::lock_guard lk(m_);
      if (stopping_ && lanes_.at(name).queue.empty()) return;
    }
  }
}

// The image buffers a job freed go back to the kernel before it is reported finished, so the
// daemon's resident size between jobs is what it holds, not its last job's peak. Skipped while
// another lane runs a job, which may still reuse them.
void Jobs::release_if_alone(const std::string& name) {
  {
    std::lock_guard lk(m_);
    for (const auto& [other, lane] : lanes_)
      if (other != name && lane.running) return;
  }
  pipeline::release_freed_buffers();
}

nlohmann::json Jobs::snapshot_locked(const Job& j) const {
  return {{"id", j.id},
          {"kind", j.kind},
          {"state", to_string(j.state)},
          {"progress", j.progress},
          {"stage", j.stage},
          {"session", j.session.empty() ? nlohmann::json() : nlohmann::json(j.session)},
          {"result", j.result},
          {"error", j.error.is_null() ? nlohmann::json() : j.error},
          {"created", j.created_s},
          {"started", j.started_s},
          {"finished", j.finished_s}};
}

nlohmann::json Jobs::snapshot(const Job& job) const {
  std::lock_guard lk(m_);
  return snapshot_locked(job);
}

nlohmann::json Jobs::status(const std::string& id) const {
  std::lock_guard lk(m_);
  auto it = jobs_.find(id);
  if (it == jobs_.end()) throw CaptureError(Kind::not_found, "job", "no job '" + id + "'");
  return snapshot_locked(*it->second);
}

nlohmann::json Jobs::list() const {
  std::lock_guard lk(m_);
  nlohmann::json out = nlohmann::json::array();
  for (const auto& [id, j] : jobs_) out.push_back(snapshot_locked(*j));
  return out;
}

bool Jobs::cancel(const std::string& id) {
  std::lock_guard lk(m_);
  auto it = jobs_.find(id);
  if (it == jobs_.end()) throw CaptureError(Kind::not_found, "job", "no job '" + id + "'");
  const auto st = it->second->state;
  if (st != JobState::queued && st != JobState::running) return false;
  it->second->cancel = true;
  cv_.notify_all();
  return true;
}

std::shared_ptr<Job> Jobs::running_capture() const {
  std::lock_guard lk(m_);
  const Lane& l = lanes_.at("capture");
  if (l.running) return l.running;
  if (!l.queue.empty()) return l.queue.front();
  return nullptr;
}

bool Jobs::capture_busy() const { return running_capture() != nullptr; }

void Jobs::update(Job& job, double progress, const std::string& stage) {
  std::lock_guard lk(m_);
  job.progress = progress;
  job.stage = stage;
}

void Jobs::set_session(Job& job, const std::string& session) {
  std::lock_guard lk(m_);
  job.session = session;
  seen_cv_.notify_all();
}

nlohmann::json Jobs::wait_for_session(const Job& job, std::chrono::milliseconds timeout) const {
  std::unique_lock lk(m_);
  seen_cv_.wait_for(lk, timeout, [&] {
    return !job.session.empty() || (job.state != JobState::queued && job.state != JobState::running);
  });
  return snapshot_locked(job);
}

}  // namespace psfcam::daemon
