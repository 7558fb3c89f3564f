#include "psfcam/drivers/device.hpp"

#include <ctime>

#include "psfcam/drivers/camera.hpp"

namespace psfcam::drivers {

const char* to_string(ErrorKind kind) {
  switch (kind) {
    case ErrorKind::invalid_setting:
      return "invalid_setting";
    case ErrorKind::not_connected:
      return "not_connected";
    case ErrorKind::lost:
      return "lost";
    case ErrorKind::timeout:
      return "timeout";
    case ErrorKind::io:
      return "io";
    case ErrorKind::busy:
      return "busy";
    case ErrorKind::unsupported:
      return "unsupported";
  }
  return "unknown";
}

const char* to_string(TriggerMode mode) {
  switch (mode) {
    case TriggerMode::free_run:
      return "free_run";
    case TriggerMode::software:
      return "software";
    case TriggerMode::external:
      return "external";
  }
  return "free_run";
}

std::optional<TriggerMode> trigger_mode_from_string(const std::string& s) {
  if (s == "free_run") return TriggerMode::free_run;
  if (s == "software") return TriggerMode::software;
  if (s == "external") return TriggerMode::external;
  return std::nullopt;
}

namespace {
std::int64_t clock_ns(clockid_t id) {
  timespec ts{};
  clock_gettime(id, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}
}  // namespace

std::int64_t monotonic_ns() { return clock_ns(CLOCK_MONOTONIC); }
std::int64_t realtime_ns() { return clock_ns(CLOCK_REALTIME); }

}  // namespace psfcam::drivers
