#include "psfcam/daemon/request_pool.hpp"

namespace psfcam::daemon {

RequestPool::RequestPool(int threads) {
  for (int i = 0; i < threads; ++i) threads_.emplace_back([this] { run(); });
}

RequestPool::~RequestPool() { stop(); }

void RequestPool::post(std::function<void()> work, const std::function<void()>& refused) {
  {
    std::lock_guard lk(m_);
    if (!stopping_) {
      queue_.push_back({std::move(work), refused});
      cv_.notify_one();
      return;
    }
  }
  refused();
}

void RequestPool::stop() {
  std::deque<Task> dropped;
  {
    std::lock_guard lk(m_);
    stopping_ = true;
    dropped.swap(queue_);
  }
  cv_.notify_all();
  for (auto& t : dropped) t.refused();
  for (auto& t : threads_)
    if (t.joinable()) t.join();
}

void RequestPool::run() {
  for (;;) {
    Task task;
    {
      std::unique_lock lk(m_);
      cv_.wait(lk, [&] { return stopping_ || !queue_.empty(); });
      if (stopping_) return;
      task = std::move(queue_.front());
      queue_.pop_front();
    }
    task.work();
  }
}

}  // namespace psfcam::daemon
