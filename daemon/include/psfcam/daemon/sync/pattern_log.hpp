#pragma once
// The aperture patterns a capture committed, and which one an exposure saw. A commit is the
// instant the modulator began switching and the instant the new pattern was stable and settled;
// an exposure sees one pattern only when no switch overlaps it.

#include <cstdint>
#include <mutex>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace psfcam::daemon::sync {

struct PatternCommit {
  int slot = -1;                     // the capture slot the pattern is for
  std::string label;                 // the pattern's label (its id in the capture's request)
  std::int64_t switch_start_ns = 0;  // host CLOCK_MONOTONIC: the modulator starts changing
  std::int64_t ready_ns = 0;         // stable plus the rig's settle time
};

// The label of the pattern shown during [start_ns, end_ns): the last commit ready by start_ns, when
// no later switch starts before end_ns; "a→b" when a switch overlaps the exposure (the frame mixes
// both); "none" before the first commit. Commits in the order they were made.
std::string pattern_during(const std::vector<PatternCommit>& commits, std::int64_t start_ns,
                           std::int64_t end_ns);

// Commits appended by the pattern thread while the frame loop reads them.
class PatternLog {
 public:
  void add(PatternCommit c);
  std::string during(std::int64_t start_ns, std::int64_t end_ns) const;
  nlohmann::json to_json() const;

 private:
  mutable std::mutex m_;
  std::vector<PatternCommit> commits_;
};

}  // namespace psfcam::daemon::sync
