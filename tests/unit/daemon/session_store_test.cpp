#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include "psfcam/daemon/session_store.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/proto/protocol.hpp"

using namespace psfcam::daemon;
namespace fs = std::filesystem;

namespace {
struct TempDir {
  fs::path path;
  TempDir() {
    path = fs::temp_directory_path() / ("psfcam-store-" + std::to_string(::getpid()) + "-" +
                                        std::to_string(reinterpret_cast<std::uintptr_t>(this)));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};
cv::Mat frame(int v) { return cv::Mat(8, 12, CV_16UC1, cv::Scalar(v)); }
}  // namespace

TEST(SessionStore, CompleteSessionHasFramesAndMeta) {
  TempDir t;
  SessionStore store(t.path);
  std::string id;
  {
    auto w = store.create("sweep", {{"plan", {{"frames", 3}}}});
    id = w->id();
    for (int i = 0; i < 3; ++i) w->add_frame(frame(i * 100), {{"index", i}});
    w->finish("complete", "", {});
  }
  const fs::path dir = store.path_of(id);
  const auto pages = psfcam::imageio::read_tiff(dir / "frames.tif");
  ASSERT_EQ(pages.size(), 3u);
  EXPECT_EQ(pages[2].at<std::uint16_t>(0, 0), 200);
  const auto meta = read_json_file(dir / "meta.json");
  EXPECT_EQ(meta["status"], "complete");
  EXPECT_EQ(meta["frames"].size(), 3u);
  EXPECT_FALSE(fs::exists(dir / "frames.tif.partial"));
  EXPECT_EQ(store.list(10)[0]["session"], id);
}

TEST(SessionStore, CaptureCutOffIsRecoveredAsIncompleteWithItsFrames) {
  TempDir t;
  std::string id;
  {
    SessionStore store(t.path);
    auto w = store.create("sweep", nlohmann::json::object());
    id = w->id();
    for (int i = 0; i < 4; ++i) w->add_frame(frame(i + 1), {{"index", i}});
    // Simulate SIGKILL: the writer is never finished; leak it so no destructor tidies up.
    (void)w.release();
  }
  SessionStore store(t.path);
  const auto recovered = store.recover();
  ASSERT_EQ(recovered.size(), 1u);
  const fs::path dir = store.path_of(id);
  const auto meta = read_json_file(dir / "meta.json");
  EXPECT_EQ(meta["status"], "incomplete");
  EXPECT_EQ(meta["frames"].size(), 4u);
  EXPECT_EQ(psfcam::imageio::read_tiff(dir / "frames.tif").size(), 4u);
  EXPECT_TRUE(store.recover().empty());  // idempotent
}

TEST(SessionStore, ReadRefusesPathsOutsideTheSession) {
  TempDir t;
  SessionStore store(t.path);
  auto w = store.create("coded_pair", nlohmann::json::object());
  w->add_frame(frame(5), {{"index", 0}});
  w->finish("complete", "", {});
  std::ofstream(t.path / "secret.txt") << "secret";
  for (const std::string bad : {"../../secret.txt", "/etc/passwd", "../", "."}) {
    SCOPED_TRACE(bad);
    try {
      store.read(w->id(), bad, 0, 100);
      FAIL() << "read " << bad;
    } catch (const SessionError& e) {
      EXPECT_EQ(e.kind(), SessionError::Kind::invalid_path);
    }
  }
  fs::create_symlink(t.path / "secret.txt", store.path_of(w->id()) / "link");
  EXPECT_THROW(store.read(w->id(), "link", 0, 100), SessionError);
  EXPECT_THROW(store.path_of("../sessions"), SessionError);
  const auto r = store.read(w->id(), "meta.json", 0, 10);
  EXPECT_EQ(psfcam::proto::base64_decode(r["data"].get<std::string>()).size(), 10u);
  EXPECT_FALSE(r["eof"].get<bool>());
}

TEST(SessionStore, DeleteRefusesTheActiveSession) {
  TempDir t;
  SessionStore store(t.path);
  auto w = store.create("sweep", nlohmann::json::object());
  EXPECT_THROW(store.remove(w->id(), w->id()), SessionError);
  w->finish("failed", "test", {});
  store.remove(w->id(), "");
  EXPECT_THROW(store.path_of(w->id()), SessionError);
}
