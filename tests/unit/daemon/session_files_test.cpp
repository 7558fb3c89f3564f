#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>

#include "psfcam/daemon/session_store.hpp"
#include "psfcam/imageio/imageio.hpp"

using namespace psfcam::daemon;
namespace fs = std::filesystem;

namespace {

struct TempDir {
  fs::path path;
  TempDir() {
    path = fs::temp_directory_path() / ("psfcam-files-" + std::to_string(::getpid()) + "-" +
                                        std::to_string(reinterpret_cast<std::uintptr_t>(this)));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

cv::Mat frame(int v) { return cv::Mat(4, 6, CV_16UC1, cv::Scalar(v)); }

unsigned mode_of(const fs::path& p) {
  struct stat st {};
  EXPECT_EQ(::lstat(p.c_str(), &st), 0) << p;
  return st.st_mode & 07777;
}

SessionError::Kind kind_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const SessionError& e) {
    return e.kind();
  }
  ADD_FAILURE() << "no SessionError";
  return SessionError::Kind::io;
}

std::string complete_session(SessionStore& store) {
  auto w = store.create("coded_pair", nlohmann::json::object());
  w->add_frame(frame(1), {{"index", 0}});
  w->finish("complete", "", {});
  return w->id();
}

}  // namespace

TEST(SessionFiles, ASymlinkedSessionFolderIsNotASession) {
  TempDir t;
  fs::create_directories(t.path / "outside");
  std::ofstream(t.path / "outside" / "shadow") << "root:secret";
  std::ofstream(t.path / "outside" / "meta.json") << R"({"status": "complete", "mode": "sweep"})";
  SessionStore store(t.path / "data");
  const std::string real = complete_session(store);
  fs::create_symlink(t.path / "outside", t.path / "data" / "sessions" / "etc");
  // The same answer as for a session that does not exist.
  EXPECT_EQ(kind_of([&] { store.path_of("etc"); }), SessionError::Kind::not_found);
  EXPECT_EQ(kind_of([&] { store.path_of("missing"); }), SessionError::Kind::not_found);
  EXPECT_EQ(kind_of([&] { store.read("etc", "shadow", 0, 100); }), SessionError::Kind::not_found);
  EXPECT_EQ(kind_of([&] { store.describe("etc"); }), SessionError::Kind::not_found);
  EXPECT_EQ(kind_of([&] { store.mark("etc", "failed", "x"); }), SessionError::Kind::not_found);
  const auto list = store.list(100);
  ASSERT_EQ(list.size(), 1u);
  EXPECT_EQ(list[0]["session"], real);
  EXPECT_TRUE(store.recover().empty());
  // Nothing was written through the link.
  EXPECT_EQ(read_json_file(t.path / "outside" / "meta.json")["status"], "complete");
}

TEST(SessionFiles, ASymlinkInsideASessionReadsLikeAMissingFile) {
  TempDir t;
  std::ofstream(t.path / "secret") << "secret";
  SessionStore store(t.path / "data");
  const std::string id = complete_session(store);
  const fs::path dir = store.path_of(id);
  fs::create_symlink(t.path / "secret", dir / "link");
  fs::create_directories(t.path / "elsewhere");
  std::ofstream(t.path / "elsewhere" / "f") << "x";
  fs::create_symlink(t.path / "elsewhere", dir / "sub");
  ASSERT_EQ(::mkfifo((dir / "fifo").c_str(), 0600), 0);
  for (const std::string f : {"link", "sub/f", "fifo", "nothing"})
    EXPECT_EQ(kind_of([&] { store.read(id, f, 0, 100); }), SessionError::Kind::not_found) << f;
  const auto files = store.describe(id)["files"];
  for (const auto& f : files) EXPECT_NE(f["name"], "link");
}

TEST(SessionFiles, TheDataDirAndItsFoldersAre0750) {
  TempDir t;
  const mode_t old = ::umask(0);
  fs::create_directories(t.path / "wide");
  fs::permissions(t.path / "wide", fs::perms::all);  // 0777, owned by this process
  {
    SessionStore fresh(t.path / "fresh");
    SessionStore wide(t.path / "wide");
    EXPECT_EQ(wide.ensure_dir("apertures"), t.path / "wide" / "apertures");
  }
  ::umask(old);
  EXPECT_EQ(mode_of(t.path / "fresh"), 0750u);
  EXPECT_EQ(mode_of(t.path / "fresh" / "sessions"), 0750u);
  EXPECT_EQ(mode_of(t.path / "wide"), 0750u);
  EXPECT_EQ(mode_of(t.path / "wide" / "apertures"), 0750u);
}

TEST(SessionFiles, EnsureDirRefusesASymlink) {
  TempDir t;
  SessionStore store(t.path / "data");
  fs::create_directories(t.path / "elsewhere");
  fs::create_symlink(t.path / "elsewhere", t.path / "data" / "apertures");
  EXPECT_THROW(store.ensure_dir("apertures"), SessionError);
}

TEST(SessionFiles, ASessionLeftCapturingIsListedIncompleteOnceNoCaptureWritesIt) {
  TempDir t;
  SessionStore store(t.path / "data");
  auto w = store.create("sweep", nlohmann::json::object());
  w->add_frame(frame(3), {{"index", 0}});
  const std::string id = w->id();
  EXPECT_EQ(store.list(10)[0]["status"], "capturing");  // its capture is running
  EXPECT_TRUE(store.is_open(id));
  // As after a full disk: the writer is gone but meta.json still says capturing.
  fs::copy_file(store.path_of(id) / "meta.json", t.path / "meta.json");
  w.reset();
  fs::copy_file(t.path / "meta.json", store.path_of(id) / "meta.json", fs::copy_options::overwrite_existing);
  EXPECT_EQ(read_json_file(store.path_of(id) / "meta.json")["status"], "capturing");
  EXPECT_FALSE(store.is_open(id));
  EXPECT_EQ(store.list(10)[0]["status"], "incomplete");
  EXPECT_EQ(store.describe(id)["meta"]["status"], "incomplete");
}

TEST(SessionFiles, MarkRewritesTheStatusAndKeepsTheFrames) {
  TempDir t;
  SessionStore store(t.path / "data");
  const std::string id = complete_session(store);
  store.mark(id, "failed", "processing failed: disk full", {{"capture_status", "complete"}});
  const auto meta = store.read_meta(id);
  EXPECT_EQ(meta["status"], "failed");
  EXPECT_EQ(meta["capture_status"], "complete");
  EXPECT_EQ(meta["frames"].size(), 1u);
  EXPECT_EQ(psfcam::imageio::read_tiff(store.path_of(id) / "frames.tif").size(), 1u);
}
