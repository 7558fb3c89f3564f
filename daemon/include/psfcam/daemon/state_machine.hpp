#pragma once
// The daemon's explicit state machine (reported by system.status):
//   idle → armed → capturing → processing → idle
//   capturing ⇄ waiting_for_user (a manual step, e.g. placing the diffuser)
//   any → fault (with a reason; a device was lost); fault → idle once devices are back
//   abort: any → idle (or fault stays fault)
// Illegal transitions throw; every transition is recorded with its reason.

#include <chrono>
#include <functional>
#include <mutex>
#include <stdexcept>
#include <string>

namespace psfcam::daemon {

enum class State { idle, armed, capturing, waiting_for_user, processing, fault };

const char* to_string(State s);

class StateMachine {
 public:
  using Listener = std::function<void(State from, State to, const std::string& reason)>;

  State state() const;
  std::string reason() const;
  // Throws std::logic_error on an illegal transition.
  void transition(State to, const std::string& reason = {});
  // Whether `to` is reachable from the current state.
  bool can_transition(State to) const;
  static bool allowed(State from, State to);
  void set_listener(Listener l);

 private:
  mutable std::mutex m_;
  State state_ = State::idle;
  std::string reason_;
  Listener listener_;
};

}  // namespace psfcam::daemon
