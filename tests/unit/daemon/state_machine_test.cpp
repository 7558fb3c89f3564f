#include "psfcam/daemon/state_machine.hpp"

#include <gtest/gtest.h>

#include <vector>

using namespace psfcam::daemon;

TEST(StateMachine, FollowsTheCaptureCycleAndReportsEveryTransition) {
  StateMachine sm;
  std::vector<std::string> seen;
  sm.set_listener([&](State a, State b, const std::string&) {
    seen.push_back(std::string(to_string(a)) + ">" + to_string(b));
  });
  sm.transition(State::armed);
  sm.transition(State::capturing);
  sm.transition(State::processing);
  sm.transition(State::idle);
  EXPECT_EQ(seen, (std::vector<std::string>{"idle>armed", "armed>capturing", "capturing>processing",
                                            "processing>idle"}));
}

TEST(StateMachine, RejectsIllegalTransitions) {
  StateMachine sm;
  EXPECT_THROW(sm.transition(State::capturing), std::logic_error);  // must arm first
  sm.transition(State::armed);
  EXPECT_THROW(sm.transition(State::processing), std::logic_error);
  EXPECT_EQ(sm.state(), State::armed);
}

TEST(StateMachine, AbortAndFaultFromAnyState) {
  for (State s : {State::idle, State::armed, State::capturing, State::waiting_for_user, State::processing,
                  State::fault}) {
    EXPECT_TRUE(StateMachine::allowed(s, State::fault)) << to_string(s);
    EXPECT_TRUE(StateMachine::allowed(s, State::idle)) << to_string(s);
  }
  EXPECT_FALSE(StateMachine::allowed(State::fault, State::armed));
}

TEST(StateMachine, WaitingForUserReturnsToCapturing) {
  StateMachine sm;
  sm.transition(State::armed);
  sm.transition(State::capturing);
  sm.transition(State::waiting_for_user, "place the diffuser");
  EXPECT_EQ(sm.reason(), "place the diffuser");
  sm.transition(State::capturing);
  EXPECT_EQ(sm.state(), State::capturing);
}
