#pragma once
// Diffuser in front of the scene (depth from diffusion). Motorised or moved by hand.

#include <chrono>

#include "psfcam/drivers/device.hpp"

namespace psfcam::drivers {

struct DiffuserInfo {
  bool motorised = false;
  double settle_ms = 200.0;
  std::string profile = "gaussian";  // "gaussian" or "pillbox"
  double angle_deg = 20.0;           // θ: std (gaussian) or half-angle (pillbox)
};

class Diffuser : public Device {
 public:
  using Device::Device;
  std::string kind() const override { return "diffuser"; }

  virtual DiffuserInfo info() const = 0;
  // Motorised only (throws DeviceError(unsupported) otherwise). Returns at once.
  virtual void set_inserted(bool inserted) = 0;
  // Blocks until the diffuser is settled in its commanded position.
  virtual void wait_settled(std::chrono::milliseconds timeout) = 0;
  virtual bool inserted() const = 0;
  // For a hand-moved diffuser: the user says it is now in (or out).
  virtual void confirm_manual(bool inserted) = 0;
};

}  // namespace psfcam::drivers
