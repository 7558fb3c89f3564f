#include "psfcam/daemon/state_machine.hpp"

namespace psfcam::daemon {

const char* to_string(State s) {
  switch (s) {
    case State::idle:
      return "idle";
    case State::armed:
      return "armed";
    case State::capturing:
      return "capturing";
    case State::waiting_for_user:
      return "waiting_for_user";
    case State::processing:
      return "processing";
    case State::fault:
      return "fault";
  }
  return "unknown";
}

bool StateMachine::allowed(State from, State to) {
  if (to == State::fault) return true;  // a device can be lost at any time
  if (to == State::idle) return true;   // abort from any state; recovery from fault
  switch (from) {
    case State::idle:
      return to == State::armed || to == State::processing;
    case State::armed:
      return to == State::capturing;
    case State::capturing:
      return to == State::processing || to == State::waiting_for_user;
    case State::waiting_for_user:
      return to == State::capturing;
    case State::processing:
      return false;
    case State::fault:
      return false;
  }
  return false;
}

State StateMachine::state() const {
  std::lock_guard lk(m_);
  return state_;
}
std::string StateMachine::reason() const {
  std::lock_guard lk(m_);
  return reason_;
}
bool StateMachine::can_transition(State to) const {
  std::lock_guard lk(m_);
  return allowed(state_, to);
}
void StateMachine::transition(State to, const std::string& reason) {
  State from;
  Listener l;
  {
    std::lock_guard lk(m_);
    from = state_;
    if (!allowed(from, to))
      throw std::logic_error(std::string("illegal state transition ") + to_string(from) + " -> " +
                             to_string(to));
    state_ = to;
    reason_ = reason;
    l = listener_;
  }
  if (l && from != to) l(from, to, reason);
}
void StateMachine::set_listener(Listener l) {
  std::lock_guard lk(m_);
  listener_ = std::move(l);
}

}  // namespace psfcam::daemon
