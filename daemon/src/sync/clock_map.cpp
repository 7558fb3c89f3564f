#include "psfcam/daemon/sync/clock_map.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

namespace psfcam::daemon::sync {

void ClockMap::add(std::int64_t camera_ns, std::int64_t host_ns) {
  pairs_.emplace_back(camera_ns, host_ns);
  // Bounded: the fit needs a few hundred pairs at most (one per frame of a stack).
  if (pairs_.size() > 4096) pairs_.erase(pairs_.begin());
  refit();
}

std::int64_t ClockMap::to_host(std::int64_t camera_ns) const {
  if (pairs_.empty()) return camera_ns;
  const double c = static_cast<double>(camera_ns - pairs_.front().first);
  return pairs_.front().first + static_cast<std::int64_t>(std::llround(offset_ns_ + (1.0 + drift_) * c));
}

// Least squares in coordinates relative to the first pair (host − camera against camera), so that
// nanosecond instants far from zero lose no precision in double.
void ClockMap::refit() {
  const auto c0 = pairs_.front().first;
  const std::size_t n = pairs_.size();
  double sx = 0, sy = 0;
  std::vector<double> xs(n), ys(n);
  for (std::size_t i = 0; i < n; ++i) {
    xs[i] = static_cast<double>(pairs_[i].first - c0);
    ys[i] = static_cast<double>(pairs_[i].second - pairs_[i].first);  // host − camera
    sx += xs[i];
    sy += ys[i];
  }
  const double mx = sx / static_cast<double>(n), my = sy / static_cast<double>(n);
  double sxx = 0, sxy = 0;
  for (std::size_t i = 0; i < n; ++i) {
    sxx += (xs[i] - mx) * (xs[i] - mx);
    sxy += (xs[i] - mx) * (ys[i] - my);
  }
  // A span under 1 ms gives no usable drift: offset only.
  drift_ = sxx > 0 && (xs.back() - xs.front()) > 1e6 ? sxy / sxx : 0.0;
  double offset = my - drift_ * mx;
  double acc = 0;
  if (kind_ == Kind::upper_bound && n >= 4 && drift_ != 0.0) {
    // Slow arrivals pull a least-squares slope: refit on the faster half (below the median).
    std::vector<double> r(n);
    for (std::size_t i = 0; i < n; ++i) r[i] = ys[i] - drift_ * xs[i];
    std::vector<double> sorted = r;
    std::nth_element(sorted.begin(), sorted.begin() + static_cast<std::ptrdiff_t>(n / 2), sorted.end());
    const double median = sorted[n / 2];
    double fx = 0, fy = 0, fxx = 0, fxy = 0, m = 0;
    for (std::size_t i = 0; i < n; ++i)
      if (r[i] <= median) {
        fx += xs[i];
        fy += ys[i];
        m += 1;
      }
    for (std::size_t i = 0; i < n; ++i)
      if (r[i] <= median) {
        fxx += (xs[i] - fx / m) * (xs[i] - fx / m);
        fxy += (xs[i] - fx / m) * (ys[i] - fy / m);
      }
    if (fxx > 0) drift_ = fxy / fxx;
  }
  if (std::abs(drift_) * 1e6 > kMaxDriftPpm) drift_ = 0.0;  // not a clock's drift: offset only
  if (drift_ == 0.0) offset = my;
  if (kind_ == Kind::upper_bound) {
    double lowest = std::numeric_limits<double>::infinity();
    for (std::size_t i = 0; i < n; ++i) lowest = std::min(lowest, ys[i] - drift_ * xs[i]);
    offset = lowest;
    for (std::size_t i = 0; i < n; ++i) acc += ys[i] - drift_ * xs[i] - offset;
    residual_us_ = acc / static_cast<double>(n) * 1e-3;
  } else {
    for (std::size_t i = 0; i < n; ++i) acc += std::pow(ys[i] - drift_ * xs[i] - offset, 2);
    residual_us_ = std::sqrt(acc / static_cast<double>(n)) * 1e-3;
  }
  // host = c + y(c), y(c) = offset + drift·(c − c0)
  offset_ns_ = offset;
}

nlohmann::json ClockMap::to_json() const {
  return {{"method",
           kind_ == Kind::exact ? "least squares on matched edges" : "lower envelope of frame arrivals"},
          {"offset_ns", offset_ns_},
          {"drift_ppm", drift_ * 1e6},
          {"residual_us", residual_us_},
          {"points", pairs_.size()}};
}

}  // namespace psfcam::daemon::sync
