#include "psfcam/daemon/session_store.hpp"

#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <functional>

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

// Runs `body` in a child process that then dies without any destructor or exit handler running,
// as a SIGKILLed daemon would. Returns the id `body` wrote to `id_file`.
std::string in_dying_child(const fs::path& id_file, const std::function<std::string()>& body) {
  const pid_t pid = ::fork();
  if (pid == 0) {
    std::string id;
    try {
      id = body();
    } catch (...) {
      ::_exit(3);
    }
    std::ofstream(id_file) << id;
    ::_exit(0);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0);
  std::string id;
  std::ifstream(id_file) >> id;
  return id;
}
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

// What a pipeline run beside the session's finish reads (finished_meta) is what finish() writes:
// the frame records, the status and the extra fields, the time stamp aside; a session without a
// frame is failed in both.
TEST(SessionStore, FinishedMetaIsWhatFinishWrites) {
  TempDir t;
  SessionStore store(t.path);
  const nlohmann::json extra = {{"counters", {{"acquired", 3}}}, {"sync", {{"strategy", "camera_master"}}}};
  for (const int frames : {3, 0}) {
    auto w = store.create("sweep", {{"plan", {{"frames", 3}}}});
    const std::string id = w->id();
    for (int i = 0; i < frames; ++i) w->add_frame(frame(i * 100), {{"index", i}, {"slot", i}});
    nlohmann::json preview = w->finished_meta("complete", "", extra);
    w->finish("complete", "", extra);
    nlohmann::json written = read_json_file(store.path_of(id) / "meta.json");
    EXPECT_EQ(preview["status"], frames > 0 ? "complete" : "failed");
    EXPECT_EQ(preview["frames"].size(), static_cast<std::size_t>(frames));
    EXPECT_EQ(preview["sync"]["strategy"], "camera_master");
    preview.erase("finished_realtime");
    written.erase("finished_realtime");
    EXPECT_EQ(preview, written) << "with " << frames << " frames";
  }
}

// A capture of `count` frames (pixel values first, first+1, …) by a process that dies before
// finishing the session, as a killed daemon would. Returns the session id.
std::string cut_off_capture(const fs::path& root, int first, int count) {
  return in_dying_child(root / "id", [&] {
    SessionStore store(root);
    auto w = store.create("sweep", nlohmann::json::object());
    for (int i = 0; i < count; ++i) w->add_frame(frame(first + i), {{"index", i}});
    return w.release()->id();  // the dying process never destroys the writer
  });
}

TEST(SessionStore, CaptureCutOffIsRecoveredAsIncompleteWithItsFrames) {
  TempDir t;
  // The writer's process dies mid-capture: nothing is finished or tidied up.
  const std::string id = cut_off_capture(t.path, 1, 4);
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

// A full disk after frames.tif was finalised: meta.json still says "capturing" and one frame's
// record never reached frames.jsonl. Recovery keeps the frames that have a record, and only those.
TEST(SessionStore, RecoveryAfterMetaCouldNotBeWrittenKeepsFramesWithRecords) {
  TempDir t;
  const std::string id = cut_off_capture(t.path, 10, 3);  // as if finish failed before meta.json
  SessionStore store(t.path);
  const fs::path dir = store.path_of(id);
  // frames.tif finalised with 3 pages; frames.jsonl.partial holds 2 records (the third was lost).
  fs::rename(psfcam::imageio::TiffAppender::partial_path(dir / "frames.tif"), dir / "frames.tif");
  {
    std::ofstream jl(dir / "frames.jsonl.partial", std::ios::trunc);
    jl << R"({"index":0})" << '\n' << R"({"index":1})" << '\n';
  }
  store.defer_recovery(id);
  EXPECT_EQ(store.recover_deferred(), std::vector<std::string>{id});
  const auto meta = read_json_file(dir / "meta.json");
  EXPECT_EQ(meta["status"], "incomplete");
  ASSERT_EQ(meta["frames"].size(), 2u);
  const auto pages = psfcam::imageio::read_tiff(dir / "frames.tif");
  ASSERT_EQ(pages.size(), 2u);  // page count matches the records again
  EXPECT_EQ(pages[1].at<std::uint16_t>(0, 0), 11);
  EXPECT_FALSE(fs::exists(dir / "frames.jsonl.partial"));
  EXPECT_TRUE(store.recover_deferred().empty());
}

// A torn last page (the write that met the full disk): the pages before it are kept.
TEST(SessionStore, RecoveryDropsATornLastPage) {
  TempDir t;
  const std::string id = cut_off_capture(t.path, 20, 3);
  SessionStore store(t.path);
  const fs::path dir = store.path_of(id);
  const fs::path partial = psfcam::imageio::TiffAppender::partial_path(dir / "frames.tif");
  fs::resize_file(partial, fs::file_size(partial) - 40);  // cut into the last page
  ASSERT_EQ(store.recover(), std::vector<std::string>{id});
  const auto meta = read_json_file(dir / "meta.json");
  EXPECT_EQ(meta["status"], "incomplete");
  const auto pages = psfcam::imageio::read_tiff(dir / "frames.tif");
  EXPECT_EQ(meta["frames"].size(), pages.size());
  EXPECT_GE(pages.size(), 2u);
  EXPECT_LE(pages.size(), 3u);
  EXPECT_EQ(pages[0].at<std::uint16_t>(0, 0), 20);
  EXPECT_FALSE(fs::exists(partial));
}
