#include "psfcam/web/session_view.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>

#include "psfcam/imageio/imageio.hpp"

using namespace psfcam::web;
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

struct TempDir {
  fs::path path;
  TempDir() {
    path = fs::temp_directory_path() / ("psfcam-view-" + std::to_string(::getpid()) + "-" +
                                        std::to_string(reinterpret_cast<std::uintptr_t>(this)));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

// A finished 3-frame sweep session of a 12-bit sensor: frame i is flat at i * 1000.
fs::path make_session(const fs::path& root, const std::string& id, bool with_index = true) {
  const fs::path dir = root / id;
  fs::create_directories(dir);
  json meta{{"format", "psfcam-session/1"},
            {"session", id},
            {"mode", "sweep"},
            {"status", "complete"},
            {"rig", {{"optics", {{"bit_depth", 12}}}}},
            {"frames", json::array({{{"index", 0}}, {{"index", 1}}, {{"index", 2}}})}};
  std::ofstream(dir / "meta.json") << meta.dump();
  std::vector<cv::Mat> pages;
  for (int i = 0; i < 3; ++i) pages.emplace_back(8, 12, CV_16UC1, cv::Scalar(i * 1000));
  psfcam::imageio::write_tiff(dir / "frames.tif", pages);
  if (with_index) {
    cv::Mat index(8, 12, CV_32F, cv::Scalar(2.0f));
    index(cv::Rect(0, 0, 6, 8)).setTo(0.0f);
    index.at<float>(3, 9) = std::numeric_limits<float>::quiet_NaN();
    psfcam::imageio::write_tiff(dir / "index.tif", index);
  }
  return dir;
}

json body(const Reply& r) { return json::parse(r.body); }

}  // namespace

TEST(SessionView, ListsOnlyFoldersWithMetaNewestFirst) {
  TempDir t;
  make_session(t.path, "20261218-100000-sweep-0001");
  make_session(t.path, "20261218-110000-sweep-0002", false);
  fs::create_directories(t.path / "not-a-session");
  const Reply r = SessionView(t.path).get("/api/sessions", "");
  ASSERT_EQ(r.status, 200);
  const json list = body(r);
  ASSERT_EQ(list.size(), 2u);
  EXPECT_EQ(list[0]["session"], "20261218-110000-sweep-0002");
  EXPECT_EQ(list[0]["has_index"], false);
  EXPECT_EQ(list[1]["frames"], 3);
  EXPECT_EQ(list[1]["has_index"], true);
}

TEST(SessionView, DescribeGivesMetaFilesAndMaps) {
  TempDir t;
  make_session(t.path, "s1");
  const json d = body(SessionView(t.path).get("/api/sessions/s1", ""));
  EXPECT_EQ(d["meta"]["mode"], "sweep");
  EXPECT_EQ(d["maps"], json::array({"index"}));
  EXPECT_EQ(d["files"].size(), 3u);
}

TEST(SessionView, RefusesNamesThatClimbOutOfTheRoot) {
  TempDir t;
  make_session(t.path / "sessions", "s1");
  std::ofstream(t.path / "secret.json") << "{}";
  const SessionView v(t.path / "sessions");
  EXPECT_EQ(v.get("/api/sessions/..", "").status, 400);
  EXPECT_EQ(v.get("/api/sessions/.hidden", "").status, 400);
  EXPECT_EQ(v.get("/api/sessions/s1/files/..", "").status, 400);
  EXPECT_EQ(v.get("/api/sessions/s1/files/.meta.json", "").status, 400);
  EXPECT_EQ(v.get("/api/sessions/s1/../../secret.json", "").status, 404);  // not a route: nothing is joined
  EXPECT_EQ(body(v.get("/api/sessions/..", ""))["error"]["field"], "session");
}

TEST(SessionView, SymlinkOutOfTheRootIsNoSession) {
  TempDir t;
  make_session(t.path / "elsewhere", "s1");
  fs::create_directories(t.path / "sessions");
  fs::create_directory_symlink(t.path / "elsewhere" / "s1", t.path / "sessions" / "s1");
  const SessionView v(t.path / "sessions");
  EXPECT_EQ(v.get("/api/sessions/s1", "").status, 404);
  EXPECT_EQ(v.get("/api/sessions/s1/frames/0.png", "").status, 404);
}

TEST(SessionView, ServesOnlyPngAndJsonFiles) {
  TempDir t;
  make_session(t.path, "s1");
  const SessionView v(t.path);
  EXPECT_EQ(v.get("/api/sessions/s1/files/meta.json", "").status, 200);
  EXPECT_EQ(v.get("/api/sessions/s1/files/frames.tif", "").status, 403);
  EXPECT_EQ(v.get("/api/sessions/s1/files/nothing.png", "").status, 404);
}

TEST(SessionView, FramePngIsScaledToTheSensorsWhiteLevel) {
  TempDir t;
  make_session(t.path, "s1");
  const Reply r = SessionView(t.path).get("/api/sessions/s1/frames/2.png", "");
  ASSERT_EQ(r.status, 200) << r.body;
  EXPECT_EQ(r.content_type, "image/png");
  EXPECT_TRUE(r.cacheable);
  const cv::Mat png = cv::imdecode(std::vector<uchar>(r.body.begin(), r.body.end()), cv::IMREAD_UNCHANGED);
  ASSERT_EQ(png.type(), CV_8UC1);
  EXPECT_EQ(png.size(), cv::Size(12, 8));
  EXPECT_NEAR(png.at<uchar>(0, 0), 2000.0 * 255.0 / 4095.0, 1.0);  // 12-bit sensor: 4095 is white
}

TEST(SessionView, FrameTifKeepsSixteenBitsAndScaleShrinks) {
  TempDir t;
  make_session(t.path, "s1");
  const Reply r = SessionView(t.path).get("/api/sessions/s1/frames/1.tif", "scale=2");
  ASSERT_EQ(r.status, 200) << r.body;
  const cv::Mat tif = cv::imdecode(std::vector<uchar>(r.body.begin(), r.body.end()), cv::IMREAD_UNCHANGED);
  ASSERT_EQ(tif.type(), CV_16UC1);
  EXPECT_EQ(tif.size(), cv::Size(6, 4));
  EXPECT_EQ(tif.at<std::uint16_t>(0, 0), 1000);
}

TEST(SessionView, BadFrameRequestsNameTheField) {
  TempDir t;
  make_session(t.path, "s1");
  const SessionView v(t.path);
  EXPECT_EQ(v.get("/api/sessions/s1/frames/3.png", "").status, 404);
  EXPECT_EQ(v.get("/api/sessions/s1/frames/x.png", "").status, 400);
  EXPECT_EQ(v.get("/api/sessions/s1/frames/1.jpg", "").status, 400);
  const Reply bad = v.get("/api/sessions/s1/frames/1.png", "scale=99");
  EXPECT_EQ(bad.status, 400);
  EXPECT_EQ(body(bad)["error"]["field"], "scale");
}

TEST(SessionView, FramesOfACaptureInProgressComeFromThePartialFile) {
  TempDir t;
  const fs::path dir = t.path / "s1";
  fs::create_directories(dir);
  std::ofstream(dir / "meta.json") << json{{"mode", "sweep"}, {"status", "capturing"}}.dump();
  psfcam::imageio::TiffAppender app(dir / "frames.tif");
  app.append(cv::Mat(4, 4, CV_16UC1, cv::Scalar(7)));
  const SessionView v(t.path);
  const Reply r = v.get("/api/sessions/s1/frames/0.tif", "");
  ASSERT_EQ(r.status, 200) << r.body;
  EXPECT_FALSE(r.cacheable);
  EXPECT_EQ(v.get("/api/sessions/s1/frames/1.tif", "").status, 404);
  app.append(cv::Mat(4, 4, CV_16UC1, cv::Scalar(9)));
  EXPECT_EQ(v.get("/api/sessions/s1/frames/1.tif", "").status, 200);
}

// A capture whose partial stack has no whole page yet is "not yet" (404), never a server error; once
// it is renamed to frames.tif, that is read.
TEST(SessionView, APartialStackWithoutAWholePageIsNotYetAnError) {
  TempDir t;
  const fs::path dir = t.path / "s1";
  fs::create_directories(dir);
  std::ofstream(dir / "meta.json") << json{{"mode", "sweep"}, {"status", "capturing"}}.dump();
  const fs::path partial = psfcam::imageio::TiffAppender::partial_path(dir / "frames.tif");
  std::ofstream(partial, std::ios::binary) << std::string("II*\0\x08\0\0\0\x0c", 9);  // header, half an IFD
  const SessionView v(t.path);
  const Reply r = v.get("/api/sessions/s1/frames/0.png", "");
  EXPECT_EQ(r.status, 404) << r.body;
  EXPECT_NE(r.body.find("still being written"), std::string::npos) << r.body;
  psfcam::imageio::write_tiff(dir / "frames.tif", {cv::Mat(4, 4, CV_16UC1, cv::Scalar(7))});
  EXPECT_EQ(v.get("/api/sessions/s1/frames/0.tif", "").status, 200);
}

TEST(SessionView, FloatMapIsWidthHeightThenFloat32) {
  TempDir t;
  make_session(t.path, "s1");
  const Reply r = SessionView(t.path).get("/api/sessions/s1/maps/index.f32", "");
  ASSERT_EQ(r.status, 200) << r.body;
  ASSERT_EQ(r.body.size(), 8u + 4u * 12u * 8u);
  std::uint32_t w = 0, h = 0;
  std::memcpy(&w, r.body.data(), 4);
  std::memcpy(&h, r.body.data() + 4, 4);
  EXPECT_EQ(w, 12u);
  EXPECT_EQ(h, 8u);
  auto at = [&](int y, int x) {
    float f = 0;
    std::memcpy(&f, r.body.data() + 8 + 4 * (y * 12 + x), 4);
    return f;
  };
  EXPECT_EQ(at(0, 0), 0.0f);
  EXPECT_EQ(at(0, 11), 2.0f);
  EXPECT_TRUE(std::isnan(at(3, 9)));
  EXPECT_EQ(SessionView(t.path).get("/api/sessions/s1/maps/depth.f32", "").status, 404);
  EXPECT_EQ(SessionView(t.path).get("/api/sessions/s1/maps/meta.f32", "").status, 400);
}

TEST(SessionView, RefocusWalksEveryFrameToTheClickedPixelsIndex) {
  TempDir t;
  make_session(t.path, "s1");
  const SessionView v(t.path);
  const json plan = body(v.get("/api/sessions/s1/refocus", "x=10&y=1&current=0"));
  EXPECT_EQ(plan["target"], 2);
  EXPECT_EQ(plan["frames"], json::array({0, 1, 2}));
  EXPECT_EQ(body(v.get("/api/sessions/s1/refocus", "x=9&y=3&current=2"))["target"], 2);  // NaN: nearest known
  const Reply outside = v.get("/api/sessions/s1/refocus", "x=40&y=1");
  EXPECT_EQ(outside.status, 400);
  EXPECT_EQ(body(outside)["error"]["field"], "x");
}

TEST(SessionView, OnlySessionHidesTheOthers) {
  TempDir t;
  make_session(t.path, "s1");
  make_session(t.path, "s2");
  const SessionView v(t.path, "s2");
  EXPECT_EQ(body(v.get("/api/sessions", "")).size(), 1u);
  EXPECT_EQ(v.get("/api/sessions/s1", "").status, 404);
  EXPECT_EQ(v.get("/api/sessions/s2", "").status, 200);
}
