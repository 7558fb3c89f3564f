#include "psfcam/daemon/events.hpp"

#include "psfcam/proto/protocol.hpp"

namespace psfcam::daemon {

const std::set<std::string>& EventBus::kinds() {
  static const std::set<std::string> k{"state", "progress", "frame", "warning", "done"};
  return k;
}

void EventBus::subscribe(std::uint64_t connection, std::set<std::string> kinds, Sink sink) {
  std::lock_guard lk(m_);
  subs_[connection] = Sub{std::move(kinds), std::move(sink)};
}

void EventBus::unsubscribe(std::uint64_t connection) {
  std::lock_guard lk(m_);
  subs_.erase(connection);
}

void EventBus::publish(const std::string& kind, const nlohmann::json& params) {
  const std::string line = proto::make_notification("event." + kind, params);
  std::lock_guard lk(m_);
  for (auto& [id, s] : subs_)
    if (s.kinds.count(kind)) s.sink(line);
}

std::size_t EventBus::subscribers() const {
  std::lock_guard lk(m_);
  return subs_.size();
}

nlohmann::json Counters::to_json() const {
  return {{"expected", expected.load()},
          {"acquired", acquired.load()},
          {"dropped", dropped.load()},
          {"duplicate", duplicate.load()},
          {"late", late.load()},
          {"missing", missing.load()},
          {"processed", processed.load()},
          {"saved", saved.load()},
          {"requests", requests.load()},
          {"errors", errors.load()},
          {"events_dropped", events_dropped.load()},
          {"connections", connections.load()},
          {"rejected_connections", rejected_connections.load()},
          {"clients_dropped", clients_dropped.load()},
          {"auth_failures", auth_failures.load()}};
}

void Counters::reset_capture() {
  expected = acquired = dropped = duplicate = late = missing = processed = saved = 0;
}

}  // namespace psfcam::daemon
