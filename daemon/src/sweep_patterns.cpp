#include "sweep_patterns.hpp"

#include <set>

#include "sync/sweep_sync_common.hpp"

namespace psfcam::daemon {
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

constexpr const char* kField = "params.params.apertures";
// A switch starts this long after the previous exposure's planned end and must be ready this long
// before the next exposure's planned start: room for a trigger or a thread that wakes a little late.
constexpr double kGuardMs = 0.5;

std::vector<std::string> pattern_list(const json& p) {
  const json& a = p.at("apertures");
  if (!a.is_array() || a.empty() || a.size() > 16)
    throw CaptureError(Kind::invalid_params, kField, std::string(kField) + ": expected 1 to 16 pattern ids");
  std::vector<std::string> ids;
  std::set<std::string> seen;
  for (std::size_t i = 0; i < a.size(); ++i) {
    const std::string field = std::string(kField) + "[" + std::to_string(i) + "]";
    if (!a[i].is_string() || a[i].get<std::string>().empty())
      throw CaptureError(Kind::invalid_params, field, field + ": expected a pattern id or file name");
    if (!seen.insert(a[i].get<std::string>()).second)
      throw CaptureError(Kind::invalid_params, field,
                         field + ": '" + a[i].get<std::string>() +
                             "' is listed twice (the list is cycled frame by frame; give each pattern once)");
    ids.push_back(a[i].get<std::string>());
  }
  return ids;
}

// Two or more patterns switch between every pair of exposures: refused when the modulator cannot.
void check_switch_time(double frame_rate_hz, double exposure_us, const drivers::ModulatorLimits& lim,
                       double settle_ms) {
  if (frame_rate_hz > lim.max_rate_hz)
    throw CaptureError(Kind::invalid_params, kField,
                       std::string(kField) + ": the modulator switches at most " +
                           std::to_string(lim.max_rate_hz) + " times a second, fewer than the sweep's " +
                           std::to_string(frame_rate_hz) +
                           " frames a second; lower frame_rate_hz or give one pattern");
  const double longest = longest_coded_exposure_us(frame_rate_hz, lim, settle_ms);
  if (exposure_us > longest)
    throw CaptureError(Kind::invalid_params, kField,
                       std::string(kField) + ": an exposure of " + std::to_string(exposure_us) +
                           " us leaves no time to switch the pattern between frames (switch " +
                           std::to_string(lim.switch_latency_ms) + " ms + settle " +
                           std::to_string(settle_ms) + " ms + 1 ms): give exposure_us at most " +
                           std::to_string(std::max(0.0, longest)) + " or lower frame_rate_hz",
                       {{"limit", "exposure_us"}, {"value", std::max(0.0, longest)}});
}

}  // namespace

void coded_sweep_timing(const CaptureRequest& req, const config::DaemonConfig& cfg, const drivers::Rig& rig,
                        double frame_rate_hz, double& exposure_us) {
  const json& p = req.params;
  if (!p.contains("apertures") || !p["apertures"].is_array() || p["apertures"].size() < 2 || !rig.aperture)
    return;
  const drivers::ModulatorLimits lim = rig.aperture->limits();
  const double settle_ms = sync_config(req, cfg).pattern_settle_ms;
  if (!p.contains("exposure_us"))
    exposure_us =
        std::min(exposure_us, std::max(0.0, longest_coded_exposure_us(frame_rate_hz, lim, settle_ms)));
  check_switch_time(frame_rate_hz, exposure_us, lim, settle_ms);
}

double longest_coded_exposure_us(double frame_rate_hz, const drivers::ModulatorLimits& limits,
                                 double settle_ms) {
  return 1e6 / frame_rate_hz - (limits.switch_latency_ms + settle_ms + 2 * kGuardMs) * 1e3;
}

std::unique_ptr<SweepPatterns> SweepPatterns::open(Run& run, const SweepInputs& in,
                                                   const sync::SyncConfig& sc) {
  const double settle_ms = sc.pattern_settle_ms;
  const json& p = run.req.params;
  if (!p.contains("apertures")) return nullptr;
  std::vector<std::string> ids = pattern_list(p);
  CaptureContext& ctx = run.ctx;
  if (!ctx.rig.aperture)
    throw CaptureError(Kind::invalid_state, kField, "this rig has no aperture modulator");
  drivers::ApertureModulator& mod = *ctx.rig.aperture;
  if (static_cast<int>(ids.size()) > mod.limits().slots)
    throw CaptureError(
        Kind::invalid_params, kField,
        std::string(kField) + ": the modulator holds " + std::to_string(mod.limits().slots) + " patterns");
  if (ids.size() > 1) check_switch_time(in.frame_rate_hz, in.exposure_us, mod.limits(), settle_ms);
  json apertures = json::object();
  for (std::size_t i = 0; i < ids.size(); ++i) {
    const std::string field = std::string(kField) + "[" + std::to_string(i) + "]";
    cv::Mat pat = resolve_pattern(ids[i], ctx.cfg, field);
    if (pat.empty()) pat = resolve_pattern("circular", ctx.cfg, field);  // "open" still needs a slot
    mod.upload(static_cast<int>(i), pat);
    apertures[ids[i]] = {{"id", ids[i]}, {"slot", i}, {"pattern", pattern_to_json(pat)}};
  }
  run.session->meta()["apertures"] = apertures;
  std::unique_ptr<SweepPatterns> s(new SweepPatterns(mod, std::move(ids), settle_ms));
  s->realtime_priority_ = sc.realtime_priority;
  sync::sleep_until_ns(s->commit(0));
  return s;
}

SweepPatterns::SweepPatterns(drivers::ApertureModulator& modulator, std::vector<std::string> labels,
                             double settle_ms)
    : modulator_(modulator), labels_(std::move(labels)), settle_ms_(settle_ms) {}

SweepPatterns::~SweepPatterns() { stop(); }

const std::string& SweepPatterns::planned(int slot) const {
  return labels_[static_cast<std::size_t>(slot) % labels_.size()];
}

std::int64_t SweepPatterns::commit(int slot) {
  const auto index = static_cast<int>(static_cast<std::size_t>(slot) % labels_.size());
  return commit_pattern(modulator_, index, slot, labels_[static_cast<std::size_t>(index)], settle_ms_, log_);
}

void SweepPatterns::start(const sync::SweepTimeline& timeline) {
  if (labels_.size() < 2) return;  // one pattern: shown before the ramp, for the whole sweep
  stop_ = false;
  thread_ = std::thread([this, timeline] { switch_all(timeline); });
}

void SweepPatterns::switch_all(sync::SweepTimeline timeline) {
  realtime_ = sync::try_realtime(realtime_priority_);
  for (int k = 1; k < timeline.slots; ++k) {
    // Slot k's pattern goes up once slot k-1's exposure is over.
    sync::sleep_until_ns(timeline.start(k - 1) + timeline.exposure_ns +
                         static_cast<std::int64_t>(kGuardMs * 1e6));
    if (stop_) return;
    try {
      commit(k);
    } catch (const std::exception& e) {
      error_ = e.what();  // the device is gone: the frames' patterns say so
      return;
    }
  }
}

void SweepPatterns::stop() {
  stop_ = true;
  if (thread_.joinable()) thread_.join();
}

json SweepPatterns::report() const {
  json j{{"patterns", labels_}, {"settle_ms", settle_ms_}, {"commits", log_.to_json()}};
  if (!realtime_.is_null()) j["realtime"] = realtime_;
  if (!error_.empty()) j["error"] = error_;
  return j;
}

}  // namespace psfcam::daemon
