#include "psfcam/config/config.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>

using namespace psfcam::config;
namespace fs = std::filesystem;

namespace {
std::string field_of(const std::string& text) {
  try {
    parse_daemon_config(text, fs::path(PSFCAM_SOURCE_DIR) / "config" / "psfcamd.json");
  } catch (const ConfigError& e) {
    return e.field();
  }
  return "<no error>";
}
}  // namespace

TEST(Config, ShippedConfigAndEveryRigProfileLoad) {
  const auto cfg = load_daemon_config(fs::path(PSFCAM_SOURCE_DIR) / "config" / "psfcamd.json");
  EXPECT_EQ(cfg.limits.max_message_bytes, 1u << 20);
  EXPECT_EQ(cfg.rig["name"], "sim-voicecoil");
  EXPECT_DOUBLE_EQ(cfg.rig["optics"]["focal_length_mm"].get<double>(), 9.0);
  int rigs = 0;
  for (const auto& e : fs::directory_iterator(fs::path(PSFCAM_SOURCE_DIR) / "config" / "rigs")) {
    SCOPED_TRACE(e.path().string());
    EXPECT_NO_THROW(load_rig(e.path()));
    ++rigs;
  }
  EXPECT_GE(rigs, 3);
}

TEST(Config, ErrorsNameTheFieldPath) {
  EXPECT_EQ(field_of(R"({"limits":{"max_clients":0}})"), "limits.max_clients");
  EXPECT_EQ(field_of(R"({"limits":{"max_clients":"many"}})"), "limits.max_clients");
  EXPECT_EQ(field_of(R"({"log_level":"loud"})"), "log_level");
  EXPECT_EQ(field_of(R"({"tcp":{"enabled":true,"token":"short"}})"), "tcp.token");
  EXPECT_EQ(field_of(R"({"tcp":{"enabled":true,"listen":"nohost","token":"0123456789abcdef"}})"),
            "tcp.listen");
  EXPECT_EQ(field_of(R"({"unknown_key":1})"), "unknown_key");
  EXPECT_EQ(field_of(R"({"rig":"rigs/does-not-exist.json"})"), "rig");
  EXPECT_EQ(
      field_of(
          R"({"rig":{"name":"r","optics":{"focal_length_mm":-1,"f_number":1,"pixel_pitch_um":1},"devices":{"camera":{"backend":"mock"}}}})"),
      "optics.focal_length_mm");
  EXPECT_EQ(
      field_of(
          R"({"rig":{"name":"r","optics":{"focal_length_mm":9,"f_number":1,"pixel_pitch_um":1},"devices":{}}})"),
      "devices.camera");
}

TEST(Config, BrokenJsonGivesLineAndColumn) {
  try {
    parse_daemon_config("{\n  \"socket\": \"/x\",\n  oops\n}", "f.json");
    FAIL() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("line 3"), std::string::npos) << e.what();
  }
}

// Found by fuzz_config: well-formed JSON with a number beyond double range made the parser throw
// out_of_range, which escaped as an uncaught exception instead of a config error.
TEST(Config, NumberBeyondDoubleRangeIsAConfigError) {
  try {
    parse_daemon_config(R"({"socket": 3.3e333333})", "f.json");
    FAIL() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("invalid JSON"), std::string::npos) << e.what();
  }
}

TEST(Config, MissingFileIsAClearError) {
  EXPECT_THROW(load_daemon_config("/nonexistent/psfcamd.json"), ConfigError);
}

// A name the system refuses to look up (longer than a file name may be) is a ConfigError naming the
// rig, not a filesystem exception that ends the process (found by fuzz_config).
TEST(Config, RigPathTheSystemRefusesIsAConfigError) {
  const std::string name(300, 'a');
  EXPECT_EQ(field_of(R"({"rig":")" + name + R"("})"), "rig");
  try {
    load_rig(fs::path("/tmp") / name);
    ADD_FAILURE() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("too long"), std::string::npos) << e.what();
  }
}

TEST(Config, RigBehindALoopOfLinksIsAConfigErrorNamingTheRig) {
  const fs::path dir = fs::temp_directory_path() / ("psfcam-config-loop-" + std::to_string(::getpid()));
  fs::create_directories(dir);
  fs::create_symlink(dir / "b.json", dir / "a.json");
  fs::create_symlink(dir / "a.json", dir / "b.json");
  try {
    parse_daemon_config(R"({"rig":"a.json"})", dir / "psfcamd.json");
    ADD_FAILURE() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_EQ(e.field(), "rig");
    EXPECT_NE(std::string(e.what()).find("cannot be read"), std::string::npos) << e.what();
  }
  fs::remove_all(dir);
}

// The focus device's travel is left to its backend by the schema; a travel that is not a number
// (a fuzzed input gave an array) is a ConfigError naming the field, not an uncaught json error.
TEST(Config, AFocusTravelThatIsNotANumberIsAConfigErrorNamingIt) {
  std::ifstream in(fs::path(PSFCAM_SOURCE_DIR) / "config" / "rigs" / "sim-voicecoil.json");
  nlohmann::json rig = nlohmann::json::parse(in);
  ASSERT_TRUE(rig["devices"].contains("focus"));
  for (const char* key : {"min_mm", "max_mm"}) {
    nlohmann::json bad = rig;
    bad["devices"]["focus"][key] = nlohmann::json::array({1, 2});
    try {
      validate_rig(bad, "rig.json");
      ADD_FAILURE() << key << ": no error";
    } catch (const ConfigError& e) {
      EXPECT_EQ(e.field(), std::string("devices.focus.") + key);
      EXPECT_NE(std::string(e.what()).find("must be a number"), std::string::npos) << e.what();
    }
  }
}

TEST(Config, RigThatIsADeviceIsRefusedUnread) {
  try {
    load_rig("/dev/zero");  // read as a file it would never end
    ADD_FAILURE() << "no error";
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("not a regular file"), std::string::npos) << e.what();
  }
}

TEST(Config, RigChecksFocusAgainstFocalLength) {
  auto rig =
      nlohmann::json::parse(R"({"name":"r","optics":{"focal_length_mm":9,"f_number":1.4,"pixel_pitch_um":2.2},
    "focus":{"mechanism":"sensor","lens_sensor_mm_at_zero":8.0},"devices":{"camera":{"backend":"mock"},"focus":{"backend":"mock","min_mm":0,"max_mm":0.5}}})");
  try {
    validate_rig(rig);
    FAIL();
  } catch (const ConfigError& e) {
    EXPECT_EQ(e.field(), "focus.lens_sensor_mm_at_zero");
  }
}

TEST(Config, HostPortParsing) {
  EXPECT_EQ(parse_host_port("127.0.0.1:7878", "f").second, 7878);
  EXPECT_EQ(parse_host_port("[::1]:80", "f").first, "::1");
  EXPECT_THROW(parse_host_port("x:0", "f"), ConfigError);
  EXPECT_THROW(parse_host_port("x:70000", "f"), ConfigError);
  EXPECT_THROW(parse_host_port(":80", "f"), ConfigError);
}

TEST(Config, ConnectionAndParsingLimitsHaveTheirDocumentedDefaults) {
  const auto c = parse_daemon_config("{}", fs::path(PSFCAM_SOURCE_DIR) / "config" / "psfcamd.json");
  EXPECT_EQ(c.limits.max_depth, 64);
  EXPECT_EQ(c.limits.max_keys, 10000u);
  EXPECT_EQ(c.limits.max_array_length, 100000u);
  EXPECT_EQ(c.limits.max_string_bytes, 65536u);
  EXPECT_EQ(c.limits.max_client_queue_bytes, 16u << 20);
  EXPECT_EQ(c.limits.max_pending_events, 4096u);
  EXPECT_EQ(c.limits.max_job_bytes, 6ull << 30);
  EXPECT_DOUBLE_EQ(c.limits.request_timeout_s, 30);
  EXPECT_DOUBLE_EQ(c.limits.idle_timeout_s, 900);
  EXPECT_EQ(c.tcp_limits.max_clients, 16);
  EXPECT_EQ(c.tcp_limits.max_unauthenticated, 4);
  EXPECT_DOUBLE_EQ(c.tcp_limits.auth_timeout_s, 5);
  EXPECT_DOUBLE_EQ(c.tcp_limits.auth_backoff_ms, 100);
  EXPECT_EQ(c.tcp_limits.max_failed_auth, 10);
  EXPECT_DOUBLE_EQ(c.tcp_limits.auth_lockout_s, 600);
}

TEST(Config, ConnectionAndParsingLimitErrorsNameTheField) {
  EXPECT_EQ(field_of(R"({"limits":{"max_depth":1}})"), "limits.max_depth");
  EXPECT_EQ(field_of(R"({"limits":{"request_timeout_s":0}})"), "limits.request_timeout_s");
  EXPECT_EQ(field_of(R"({"limits":{"max_client_queue_bytes":10}})"), "limits.max_client_queue_bytes");
  EXPECT_EQ(field_of(R"({"tcp":{"max_unauthenticated":0}})"), "tcp.max_unauthenticated");
  EXPECT_EQ(field_of(R"({"tcp":{"auth_timeout_s":-1}})"), "tcp.auth_timeout_s");
}

TEST(Config, UnauthenticatedTcpSlotsNeverExceedTheTcpSlots) {
  const auto c = parse_daemon_config(R"({"tcp":{"max_clients":2,"max_unauthenticated":8}})",
                                     fs::path(PSFCAM_SOURCE_DIR) / "config" / "psfcamd.json");
  EXPECT_EQ(c.tcp_limits.max_unauthenticated, 2);
}
