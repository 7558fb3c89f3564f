// Trigger-to-edge latency on any TriggerIo (gpiod, USB controller, mock loopback).
#include <algorithm>
#include <cmath>
#include <thread>
#include <vector>

#include "psfcam/drivers/device.hpp"
#include "psfcam/drivers/trigger_io.hpp"

namespace psfcam::drivers {

void TriggerIo::arm_position_pulses(const std::string&, const std::vector<double>&,
                                    std::chrono::microseconds) {
  throw DeviceError(
      ErrorKind::unsupported, name(),
      name() + " (" + backend() + ") cannot emit pulses at actuator positions (sync controller_master)");
}

nlohmann::json LatencyStats::to_json() const {
  return {{"pulses", pulses}, {"observed", observed}, {"mean_us", mean_us},
          {"std_us", std_us}, {"min_us", min_us},     {"max_us", max_us}};
}

LatencyStats measure_trigger_latency(TriggerIo& io, const std::string& output, const std::string& input,
                                     int count, std::chrono::microseconds width,
                                     std::chrono::milliseconds period) {
  LatencyStats s;
  std::vector<double> lat_us;
  for (int i = 0; i < count; ++i) {
    const std::int64_t start = monotonic_ns();
    const std::int64_t t = io.pulse(output, width);
    ++s.pulses;
    // The rising edge this pulse caused: skip falling edges and edges from before it.
    for (;;) {
      const std::int64_t left_ms = (start + period.count() * 1'000'000 - monotonic_ns()) / 1'000'000;
      if (left_ms <= 0) break;
      const auto e = io.wait_edge(input, std::chrono::milliseconds(left_ms));
      if (!e) break;
      if (!e->rising || e->timestamp_ns < t) continue;
      lat_us.push_back(static_cast<double>(e->timestamp_ns - t) * 1e-3);
      break;
    }
    const std::int64_t rest = start + period.count() * 1'000'000 - monotonic_ns();
    if (rest > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(rest));
  }
  s.observed = static_cast<int>(lat_us.size());
  if (lat_us.empty()) return s;
  double sum = 0, sq = 0;
  for (double v : lat_us) sum += v, sq += v * v;
  s.mean_us = sum / s.observed;
  s.std_us =
      s.observed > 1 ? std::sqrt(std::max(0.0, (sq - sum * sum / s.observed) / (s.observed - 1))) : 0.0;
  s.min_us = *std::min_element(lat_us.begin(), lat_us.end());
  s.max_us = *std::max_element(lat_us.begin(), lat_us.end());
  return s;
}

}  // namespace psfcam::drivers
