#pragma once
// Event fan-out to subscribed connections (JSON-RPC notifications "event.<kind>"), and the live
// counters system.status reports.

#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <set>
#include <string>

namespace psfcam::daemon {

class EventBus {
 public:
  // sink receives a complete line (notification + '\n'); must be thread-safe and non-blocking.
  using Sink = std::function<void(const std::string& line)>;
  static const std::set<std::string>& kinds();  // state, progress, frame, warning, done

  void subscribe(std::uint64_t connection, std::set<std::string> kinds, Sink sink);
  void unsubscribe(std::uint64_t connection);
  // Sends `params` as notification "event.<kind>" to every subscriber of that kind.
  void publish(const std::string& kind, const nlohmann::json& params);
  std::size_t subscribers() const;

 private:
  struct Sub {
    std::set<std::string> kinds;
    Sink sink;
  };
  mutable std::mutex m_;
  std::map<std::uint64_t, Sub> subs_;
};

// Capture and server counters (expected/acquired/dropped/processed/saved and friends).
struct Counters {
  std::atomic<std::uint64_t> expected{0}, acquired{0}, dropped{0}, duplicate{0}, late{0}, missing{0},
      processed{0}, saved{0};
  std::atomic<std::uint64_t> requests{0}, errors{0}, events_dropped{0}, connections{0},
      rejected_connections{0};
  // Connections closed by a limit or a timeout (queue budget, request/auth/idle timeout), failed tokens.
  std::atomic<std::uint64_t> clients_dropped{0}, auth_failures{0};
  nlohmann::json to_json() const;
  void reset_capture();
};

}  // namespace psfcam::daemon
