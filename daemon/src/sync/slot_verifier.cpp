#include "psfcam/daemon/sync/slot_verifier.hpp"

#include <cmath>
#include <sstream>

namespace psfcam::daemon::sync {
using nlohmann::json;

SlotVerifier::SlotVerifier(std::vector<SlotPlan> plan, double step_mm, double tolerance_steps)
    : plan_(std::move(plan)), slots_(plan_.size()), step_(step_mm), tolerance_(tolerance_steps) {}

SlotVerifier::Outcome SlotVerifier::record(int slot, const Observation& obs) {
  if (slot < 0 || slot >= slots()) return Outcome::outside;
  Slot& s = slots_[static_cast<std::size_t>(slot)];
  if (s.filled) {
    s.reasons.push_back("duplicate: a second frame (sequence " + std::to_string(obs.sequence) +
                        ") was exposed for this slot and discarded");
    return Outcome::duplicate;
  }
  s.filled = true;
  s.obs = obs;
  const double commanded = plan_[static_cast<std::size_t>(slot)].commanded_mm;
  s.deviation = step_ > 0 && std::isfinite(commanded) ? (obs.position_mid_mm - commanded) / step_ : 0.0;
  return Outcome::accepted;
}

void SlotVerifier::flag(int slot, const std::string& reason) {
  if (slot < 0 || slot >= slots()) return;
  slots_[static_cast<std::size_t>(slot)].reasons.push_back(reason);
}

bool SlotVerifier::filled(int slot) const {
  return slot >= 0 && slot < slots() && slots_[static_cast<std::size_t>(slot)].filled;
}

bool SlotVerifier::flagged(int slot) const {
  return slot >= 0 && slot < slots() && !slots_[static_cast<std::size_t>(slot)].reasons.empty();
}

int SlotVerifier::filled_count() const {
  int n = 0;
  for (const auto& s : slots_) n += s.filled ? 1 : 0;
  return n;
}

int SlotVerifier::missing() const { return slots() - filled_count(); }

// Every reason a slot is not ok: the faults flagged for it plus what its measurement shows.
std::vector<std::string> SlotVerifier::reasons(std::size_t i) const {
  const Slot& s = slots_[i];
  std::vector<std::string> out = s.reasons;
  if (!s.filled) {
    out.insert(out.begin(), "missing: no frame was exposed for this slot");
    return out;
  }
  if (!std::isfinite(s.deviation)) {
    out.push_back("off plan: no position was measured during the exposure");
  } else if (std::abs(s.deviation) > tolerance_) {
    std::ostringstream m;
    m.precision(3);
    m << "off plan: mid-exposure position " << s.deviation << " steps from the planned one (tolerance "
      << tolerance_ << ")";
    out.push_back(m.str());
  }
  const std::string& want = plan_[i].pattern;
  if (!want.empty() && s.obs.pattern != want)
    out.push_back("wrong pattern: the aperture showed '" + s.obs.pattern + "', the slot needs '" + want +
                  "'");
  return out;
}

int SlotVerifier::failed() const {
  int n = 0;
  for (std::size_t i = 0; i < slots_.size(); ++i) n += reasons(i).empty() ? 0 : 1;
  return n;
}

std::vector<double> SlotVerifier::deviations() const {
  std::vector<double> d;
  for (const auto& s : slots_)
    if (s.filled) d.push_back(s.deviation);
  return d;
}

namespace {
json finite(double x) { return std::isfinite(x) ? json(x) : json(nullptr); }
}  // namespace

json SlotVerifier::to_json() const {
  json out = json::array();
  for (std::size_t i = 0; i < slots_.size(); ++i) {
    const Slot& s = slots_[i];
    const auto why = reasons(i);
    json j{
        {"slot", i}, {"ok", why.empty()}, {"reasons", why}, {"commanded_mm", finite(plan_[i].commanded_mm)}};
    if (!plan_[i].pattern.empty()) j["planned_pattern"] = plan_[i].pattern;
    if (s.filled) {
      j["sequence"] = s.obs.sequence;
      j["exposure_start_ns"] = s.obs.exposure_start_ns;
      j["exposure_end_ns"] = s.obs.exposure_end_ns;
      j["position_mm"] = {{"start", finite(s.obs.position_start_mm)},
                          {"mid", finite(s.obs.position_mid_mm)},
                          {"end", finite(s.obs.position_end_mm)}};
      j["pattern"] = s.obs.pattern.empty() ? json(nullptr) : json(s.obs.pattern);
      j["deviation_steps"] = step_ > 0 ? finite(s.deviation) : json(nullptr);
    }
    out.push_back(j);
  }
  return out;
}

std::string SlotVerifier::summary() const {
  const int bad = failed();
  if (bad == 0) return {};
  std::string s = std::to_string(bad) + " of " + std::to_string(slots()) + " slots failed";
  int listed = 0;
  for (std::size_t i = 0; i < slots_.size() && listed < 5; ++i) {
    const auto why = reasons(i);
    if (why.empty()) continue;
    std::string all = why.front();
    for (std::size_t k = 1; k < why.size(); ++k) all += ", " + why[k];
    s += (listed == 0 ? ": " : "; ") + std::string("slot ") + std::to_string(i) + " " + all;
    ++listed;
  }
  if (bad > listed) s += "; …";
  return s;
}

}  // namespace psfcam::daemon::sync
