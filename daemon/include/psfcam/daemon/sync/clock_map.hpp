#pragma once
// Maps a camera's own clock to the host's CLOCK_MONOTONIC: host = offset + (1 + drift) · camera,
// fitted from pairs of instants known on both clocks. Nothing about the camera clock is assumed
// (a camera whose clock happens to be the host's fits offset 0, drift 0).
//
// Two kinds of pairs:
// - exact pairs (a strobe edge or a trigger on the host clock against the frame's sensor
//   timestamp): least squares; the residual is the pairs' jitter.
// - upper bounds (a frame's arrival on the host, which comes after its exposure end by an unknown,
//   positive transfer time): the drift is fitted by least squares and the offset is moved down to
//   the earliest arrival (the lower envelope), so the mapped instant errs late by at most the
//   smallest transfer time seen.
//
// A fitted drift beyond kMaxDriftPpm is not a clock's: camera and host oscillators differ by tens
// of ppm. Such a slope comes from pairs whose spread is larger than their span (a camera that
// services triggers on its own tick, a few pairs close together), and extrapolating it misplaces
// every later frame; the map then keeps the offset alone (drift 0) until the pairs give a slope
// within the bound.

#include <cstdint>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace psfcam::daemon::sync {

class ClockMap {
 public:
  enum class Kind { exact, upper_bound };
  static constexpr double kMaxDriftPpm = 1000.0;
  explicit ClockMap(Kind kind) : kind_(kind) {}

  // One pair: the same instant on the camera clock and on the host clock (or, for upper_bound, a
  // host instant known to be at or after it). Refits.
  void add(std::int64_t camera_ns, std::int64_t host_ns);
  bool ready() const { return !pairs_.empty(); }
  std::size_t points() const { return pairs_.size(); }
  // The host instant of a camera instant. Before any pair: the camera instant unchanged.
  std::int64_t to_host(std::int64_t camera_ns) const;
  double offset_ns() const { return offset_ns_; }
  double drift_ppm() const { return drift_ * 1e6; }
  // RMS of the pairs about the fit (exact), or mean of (host − mapped) (upper_bound: the mean
  // transfer time above the fastest one), in microseconds.
  double residual_us() const { return residual_us_; }
  nlohmann::json to_json() const;

 private:
  void refit();
  Kind kind_;
  std::vector<std::pair<std::int64_t, std::int64_t>> pairs_;
  double offset_ns_ = 0, drift_ = 0, residual_us_ = 0;
};

}  // namespace psfcam::daemon::sync
