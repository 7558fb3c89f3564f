#pragma once
// One actuator move from rest, as the simulated actuators make it (the mock focus actuator and
// the simulated USB board's voice coil): it starts at t0_ns from p0 towards p1, accelerates at a
// to the cruise speed v, cruises and decelerates at a to rest at p1; triangular when the move is
// too short to reach v. Units are the caller's (mm or µm, per s and per s²).

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace psfcam::drivers::mock {

struct TrapezoidalMove {
  std::int64_t t0_ns = 0;
  double p0 = 0, p1 = 0, v = 1, a = 1;

  double duration_s() const {
    const double d = std::abs(p1 - p0);
    if (d == 0) return 0;
    if (d < v * v / a) return 2.0 * std::sqrt(d / a);
    return 2.0 * v / a + (d - v * v / a) / v;
  }
  std::int64_t end_ns() const { return t0_ns + static_cast<std::int64_t>(duration_s() * 1e9); }
  double at(std::int64_t t_ns) const {
    const double t = static_cast<double>(t_ns - t0_ns) * 1e-9;
    const double d = std::abs(p1 - p0), dir = p1 >= p0 ? 1.0 : -1.0;
    if (t <= 0 || d == 0) return p0;
    const double total = duration_s();
    if (t >= total) return p1;
    const double ta = std::min(v / a, total / 2);  // the accelerating phase
    const double vp = a * ta;                      // the speed reached
    double s;
    if (t < ta)
      s = 0.5 * a * t * t;
    else if (t < total - ta)
      s = 0.5 * vp * ta + vp * (t - ta);
    else
      s = d - 0.5 * a * (total - t) * (total - t);
    return p0 + dir * s;
  }
};

}  // namespace psfcam::drivers::mock
