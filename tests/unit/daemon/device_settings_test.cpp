#include "psfcam/daemon/device_settings.hpp"

#include <gtest/gtest.h>

#include <filesystem>

#include "psfcam/config/config.hpp"
#include "psfcam/drivers/factory.hpp"

using namespace psfcam;
using nlohmann::json;

namespace {

// The simulated LCoS rig: one mock device of every kind.
drivers::Rig lcos_rig() {
  return drivers::make_rig(
      config::load_rig(std::filesystem::path(PSFCAM_SOURCE_DIR) / "config/rigs/sim-lcos.json"));
}

// The field check_device_settings names, or "" when it accepts the settings.
std::string refused_field(const drivers::Rig& rig, const drivers::Device& d, const json& settings) {
  try {
    daemon::check_device_settings(rig, d, settings);
  } catch (const daemon::CaptureError& e) {
    EXPECT_EQ(e.kind(), daemon::CaptureError::Kind::invalid_params) << e.what();
    EXPECT_EQ(e.data().value("device", ""), d.name());
    return e.field().empty() ? "?" : e.field();
  }
  return "";
}

}  // namespace

TEST(DeviceSettings, AcceptsEveryKeyOfItsKindAtTheDevicesLimits) {
  const auto rig = lcos_rig();
  const auto cam = rig.camera->limits();
  // bit_depth only hardware cameras set: the daemon passes it, the mock driver refuses it itself.
  EXPECT_EQ(refused_field(rig, *rig.camera,
                          {{"width", cam.max_width},
                           {"height", cam.max_height},
                           {"bit_depth", 12},
                           {"exposure_us", cam.min_exposure_us},
                           {"gain_db", cam.max_gain_db},
                           {"frame_rate_hz", cam.max_frame_rate_hz},
                           {"trigger", "software"},
                           {"trigger_source", "Line0"}}),
            "");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"width", static_cast<double>(cam.max_width)}}),
            "");  // a whole float
  EXPECT_EQ(refused_field(rig, *rig.focus, {{"target_mm", rig.focus->limits().max_mm}, {"speed_mm_s", 1}}),
            "");
  EXPECT_EQ(refused_field(rig, *rig.aperture, {{"selected", rig.aperture->limits().slots - 1}}), "");
  EXPECT_EQ(refused_field(rig, *rig.diffuser, {{"inserted", true}}), "");
  EXPECT_EQ(refused_field(rig, *rig.trigger, json::object()), "");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"inject_fault", "drop_next"}}), "");
}

TEST(DeviceSettings, NonObjectSettingsAreRefusedNamingSettings) {
  const auto rig = lcos_rig();
  EXPECT_EQ(refused_field(rig, *rig.camera, json::array({1, 2})), "params.settings");
  EXPECT_EQ(refused_field(rig, *rig.focus, 3), "params.settings");
}

TEST(DeviceSettings, UnknownKeysAreRefusedByName) {
  const auto rig = lcos_rig();
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"gain_db", 1}, {"shutter", 1}}), "params.settings.shutter");
  EXPECT_EQ(refused_field(rig, *rig.trigger, {{"anything", 1}}), "params.settings.anything");
  EXPECT_EQ(refused_field(rig, *rig.diffuser, {{"inject_fault", "disconnect"}}),
            "params.settings.inject_fault");
}

TEST(DeviceSettings, ValuesOutsideTheDevicesOwnLimitsAreRefused) {
  const auto rig = lcos_rig();
  const auto cam = rig.camera->limits();
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"width", cam.max_width + 1}}), "params.settings.width");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"height", 0}}), "params.settings.height");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"gain_db", cam.max_gain_db + 0.5}}), "params.settings.gain_db");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"exposure_us", cam.min_exposure_us / 2}}),
            "params.settings.exposure_us");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"frame_rate_hz", 0}}), "params.settings.frame_rate_hz");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"exposure_us", 1e300}}), "params.settings.exposure_us");
  const auto focus = rig.focus->limits();
  EXPECT_EQ(refused_field(rig, *rig.focus, {{"target_mm", focus.max_mm + 0.01}}),
            "params.settings.target_mm");
  EXPECT_EQ(refused_field(rig, *rig.focus, {{"target_mm", focus.min_mm}, {"speed_mm_s", -1}}),
            "params.settings.speed_mm_s");
  EXPECT_EQ(refused_field(rig, *rig.aperture, {{"selected", rig.aperture->limits().slots}}),
            "params.settings.selected");
}

TEST(DeviceSettings, WrongTypesAndFractionalCountsAreRefused) {
  const auto rig = lcos_rig();
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"width", 640.5}}), "params.settings.width");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"gain_db", "6"}}), "params.settings.gain_db");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"trigger", "sometimes"}}), "params.settings.trigger");
  EXPECT_EQ(refused_field(rig, *rig.aperture, {{"selected", 1.5}}), "params.settings.selected");
  EXPECT_EQ(refused_field(rig, *rig.diffuser, {{"inserted", 1}}), "params.settings.inserted");
  EXPECT_EQ(refused_field(rig, *rig.focus, {{"inject_fault", 5}}), "params.settings.inject_fault");
  EXPECT_EQ(refused_field(rig, *rig.camera, {{"inject_fault", 7}}), "params.settings.inject_fault");
}

// The mock drivers refuse the same on their own (the CLI and tests call them without the daemon).
TEST(DeviceSettings, MockDriversRefuseFractionsAndUntypedFaultsThemselves) {
  const auto rig = lcos_rig();
  rig.camera->connect();
  rig.focus->connect();
  rig.aperture->connect();
  const int width = rig.camera->settings().width;
  EXPECT_THROW(rig.camera->set({{"width", 640.5}}), drivers::DeviceError);
  EXPECT_EQ(rig.camera->settings().width, width);
  EXPECT_THROW(rig.aperture->set({{"selected", 1.5}}), drivers::DeviceError);
  EXPECT_THROW(rig.focus->set({{"inject_fault", 5}}), drivers::DeviceError);
  EXPECT_TRUE(rig.focus->connected());
  EXPECT_THROW(rig.aperture->set({{"inject_fault", json::array()}}), drivers::DeviceError);
  EXPECT_THROW(rig.focus->set({{"inject_fault", "drop_next"}}), drivers::DeviceError);  // the camera's only
  EXPECT_TRUE(rig.aperture->connected());
}
