#pragma once
// Common base of every device driver: identity, capability description, settings, connection.
// Ownership: the daemon's device manager owns each device (std::unique_ptr); the sequencer borrows it.

#include <cstdint>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

namespace psfcam::drivers {

// Why a device operation failed. `lost` means the device vanished (unplugged, link down);
// the daemon goes to `fault` naming the device and tries to reconnect.
enum class ErrorKind { invalid_setting, not_connected, lost, timeout, io, busy, unsupported };

const char* to_string(ErrorKind kind);

class DeviceError : public std::runtime_error {
 public:
  DeviceError(ErrorKind kind, std::string device, std::string message, std::string field = {})
      : std::runtime_error(std::move(message)),
        kind_(kind),
        device_(std::move(device)),
        field_(std::move(field)) {}
  ErrorKind kind() const { return kind_; }
  const std::string& device() const { return device_; }
  // The setting that was rejected (for invalid_setting), empty otherwise.
  const std::string& field() const { return field_; }

 private:
  ErrorKind kind_;
  std::string device_;
  std::string field_;
};

class Device {
 public:
  explicit Device(std::string name) : name_(std::move(name)) {}
  virtual ~Device() = default;
  Device(const Device&) = delete;
  Device& operator=(const Device&) = delete;

  // Name given in the rig profile (e.g. "camera", "focus").
  const std::string& name() const { return name_; }
  // "camera", "focus_actuator", "aperture_modulator", "trigger_io", "diffuser".
  virtual std::string kind() const = 0;
  // "mock", "aravis", "libcamera", "modbus", "usb", "gpiod", "fbdev", ...
  virtual std::string backend() const = 0;

  // backend, model, capabilities, limits and live counters, as one JSON object.
  virtual nlohmann::json describe() const = 0;
  // Current settings (the same keys `set` accepts).
  virtual nlohmann::json get() const = 0;
  // Apply some settings. Validates every key first and applies none if one is bad: throws
  // DeviceError(invalid_setting, name, message, field) naming the first offending key.
  virtual void set(const nlohmann::json& settings) = 0;

  virtual void connect() = 0;
  virtual void disconnect() = 0;
  virtual bool connected() const = 0;

 private:
  std::string name_;
};

// Host clocks, in nanoseconds.
std::int64_t monotonic_ns();
std::int64_t realtime_ns();

}  // namespace psfcam::drivers
