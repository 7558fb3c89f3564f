// The example real-rig profiles load through the config validator and their device entries parse
// with the backends' own parsers (so the examples in docs/hardware.md cannot rot unnoticed).
#include <gtest/gtest.h>

#include <filesystem>

#include "psfcam/config/config.hpp"
#include "psfcam/drivers/aravis/aravis_camera.hpp"
#include "psfcam/drivers/modbus/modbus_actuator.hpp"
#include "psfcam/drivers/usb/rig_controller.hpp"

namespace fs = std::filesystem;

TEST(HwRigProfiles, EveryExampleLoadsAndItsDevicesParse) {
  int checked = 0;
  for (const auto& e : fs::directory_iterator(fs::path(PSFCAM_SOURCE_DIR) / "config" / "rigs")) {
    const std::string name = e.path().filename().string();
    if (name.rfind("hw-", 0) != 0 || e.path().extension() != ".json") continue;
    SCOPED_TRACE(name);
    const nlohmann::json rig = psfcam::config::load_rig(e.path());
    const auto& devices = rig.at("devices");
    for (const auto& [device, cfg] : devices.items()) {
      if (!cfg.contains("backend")) continue;  // an absent device the loader filled in as {}
      const std::string backend = cfg.at("backend");
      if (backend == "aravis") {
        EXPECT_NO_THROW(psfcam::drivers::aravis::parse_aravis_config(device, cfg));
      } else if (backend == "modbus") {
        EXPECT_NO_THROW(psfcam::drivers::modbus::parse_register_map(device, cfg));
      } else if (backend == "usb") {
        EXPECT_NO_THROW(psfcam::drivers::usb::parse_usb_identity(device, cfg));
      }
    }
    ++checked;
  }
  EXPECT_EQ(checked, 3);
}
