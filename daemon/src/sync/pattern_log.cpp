#include "psfcam/daemon/sync/pattern_log.hpp"

namespace psfcam::daemon::sync {

std::string pattern_during(const std::vector<PatternCommit>& commits, std::int64_t start_ns,
                           std::int64_t end_ns) {
  const PatternCommit* shown = nullptr;
  const PatternCommit* overlapping = nullptr;
  for (const PatternCommit& c : commits) {
    if (c.ready_ns <= start_ns)
      shown = &c;
    else if (c.switch_start_ns < end_ns && !overlapping)
      overlapping = &c;
  }
  const std::string before = shown ? shown->label : "none";
  if (overlapping) return before + "→" + overlapping->label;
  return before;
}

void PatternLog::add(PatternCommit c) {
  std::lock_guard lk(m_);
  commits_.push_back(std::move(c));
}

std::string PatternLog::during(std::int64_t start_ns, std::int64_t end_ns) const {
  std::lock_guard lk(m_);
  return pattern_during(commits_, start_ns, end_ns);
}

nlohmann::json PatternLog::to_json() const {
  std::lock_guard lk(m_);
  nlohmann::json out = nlohmann::json::array();
  for (const PatternCommit& c : commits_)
    out.push_back({{"slot", c.slot},
                   {"pattern", c.label},
                   {"switch_start_ns", c.switch_start_ns},
                   {"ready_ns", c.ready_ns}});
  return out;
}

}  // namespace psfcam::daemon::sync
