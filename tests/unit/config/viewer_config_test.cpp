// The `http` section of the daemon config (the browser viewer).
#include <gtest/gtest.h>

#include <filesystem>

#include "psfcam/config/config.hpp"

using namespace psfcam::config;
namespace fs = std::filesystem;

namespace {
const fs::path kConfig = fs::path(PSFCAM_SOURCE_DIR) / "config" / "psfcamd.json";

std::string error_of(const std::string& text) {
  try {
    parse_daemon_config(text, kConfig);
  } catch (const ConfigError& e) {
    return e.field() + " | " + e.what();
  }
  return "<no error>";
}
}  // namespace

TEST(ViewerConfig, OffByDefaultAndOnTheLoopback) {
  const auto shipped = load_daemon_config(kConfig);
  EXPECT_FALSE(shipped.http_enabled);
  const auto bare = parse_daemon_config("{}", kConfig);
  EXPECT_FALSE(bare.http_enabled);
  EXPECT_EQ(bare.http_listen, "127.0.0.1:8080");
  const auto on = parse_daemon_config(R"({"http":{"enabled":true}})", kConfig);
  EXPECT_TRUE(on.http_enabled);
}

TEST(ViewerConfig, BeyondTheLoopbackNeedsTheToken) {
  const std::string e = error_of(R"({"http":{"enabled":true,"listen":"0.0.0.0:8080"}})");
  EXPECT_EQ(e.rfind("http.listen | ", 0), 0u) << e;
  EXPECT_NE(e.find("tcp.token"), std::string::npos) << e;
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"listen":"[::]:8080"}})").rfind("http.listen", 0), 0u);
  EXPECT_EQ(
      error_of(R"({"http":{"enabled":true,"listen":"0.0.0.0:8080"},"tcp":{"token":"0123456789abcdef"}})"),
      "<no error>");
  // Off, nothing is checked: a config may carry a listen address for later.
  EXPECT_EQ(error_of(R"({"http":{"enabled":false,"listen":"0.0.0.0:8080"}})"), "<no error>");
}

TEST(ViewerConfig, LoopbackNeedsNoToken) {
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"listen":"127.0.0.1:9000"}})"), "<no error>");
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"listen":"[::1]:9000"}})"), "<no error>");
}

TEST(ViewerConfig, BadListenNamesTheField) {
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"listen":"localhost:8080"}})").rfind("http.listen | ", 0),
            0u);
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"listen":"127.0.0.1"}})").rfind("http.listen", 0), 0u);
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"port":1}})").rfind("http.port", 0), 0u);
}

TEST(ViewerConfig, ChartsDirIsRelativeToTheConfigAndMustBeAFolderWhenOn) {
  EXPECT_TRUE(parse_daemon_config("{}", kConfig).http_charts_dir.empty());  // the default folder
  const auto rel = parse_daemon_config(R"({"http":{"charts_dir":"rigs"}})", kConfig);
  EXPECT_EQ(rel.http_charts_dir, kConfig.parent_path() / "rigs");
  EXPECT_EQ(error_of(R"({"http":{"enabled":true,"charts_dir":"rigs"}})"), "<no error>");
  EXPECT_EQ(
      error_of(R"({"http":{"enabled":true,"charts_dir":"no-such-folder"}})").rfind("http.charts_dir | ", 0),
      0u);
  // Off, nothing is checked.
  EXPECT_EQ(error_of(R"({"http":{"enabled":false,"charts_dir":"no-such-folder"}})"), "<no error>");
}
