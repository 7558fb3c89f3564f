#pragma once
// Session folders under the data dir (docs/session-format.md). A capture writes frames.tif through
// a TiffAppender (frames.tif.partial until finished) and one line per frame to frames.jsonl, both
// flushed per frame, and meta.json atomically at start and end. After a crash or SIGKILL, recover()
// turns any session still marked `capturing` into an `incomplete` one with the frames that reached
// the disk: never a corrupt file.

#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "psfcam/imageio/imageio.hpp"

namespace psfcam::daemon {

// Mode of the data dir and the folders in it (with the daemon's umask 0027, files are 0640).
constexpr unsigned kDataDirMode = 0750;
constexpr std::uint64_t kMaxMetaBytes = 64u << 20;  // meta.json of a session (per-frame records)

class SessionError : public std::runtime_error {
 public:
  enum class Kind { not_found, invalid_path, io, busy };
  SessionError(Kind kind, std::string field, const std::string& message)
      : std::runtime_error(message), kind_(kind), field_(std::move(field)) {}
  Kind kind() const { return kind_; }
  const std::string& field() const { return field_; }

 private:
  Kind kind_;
  std::string field_;
};

// One capture being written.
class SessionWriter {
 public:
  SessionWriter(std::filesystem::path dir, nlohmann::json meta);
  ~SessionWriter();
  const std::filesystem::path& dir() const { return dir_; }
  const std::string& id() const { return id_; }
  // Appends the frame's image to frames.tif and its record to frames.jsonl (both flushed).
  void add_frame(const cv::Mat& image16, const nlohmann::json& record);
  std::size_t frames() const { return records_.size(); }
  std::uint64_t bytes_written() const;
  // Writes the final meta.json with `status` ("complete", "incomplete", "failed") and counters.
  // Throws imageio::ImageIoError when meta.json cannot be written (full disk); the partial files
  // are then kept for SessionStore::recover.
  void finish(const std::string& status, const std::string& reason, const nlohmann::json& extra);
  // meta.json as finish() with these arguments will write it (its time stamp aside), written
  // nowhere: what a pipeline run beside the finish reads instead of the file.
  nlohmann::json finished_meta(const std::string& status, const std::string& reason,
                               const nlohmann::json& extra) const;
  nlohmann::json& meta() { return meta_; }

 private:
  void write_meta();
  std::filesystem::path dir_;
  std::string id_;
  nlohmann::json meta_;
  std::unique_ptr<imageio::TiffAppender> tiff_;
  std::ofstream jsonl_;
  std::vector<nlohmann::json> records_;
  bool finished_ = false;
  std::function<void()> on_closed_;  // set by SessionStore::create
  friend class SessionStore;
};

class SessionStore {
 public:
  explicit SessionStore(std::filesystem::path data_dir);
  const std::filesystem::path& root() const { return root_; }

  // Creates a new session folder and its initial meta.json (status capturing).
  std::unique_ptr<SessionWriter> create(const std::string& mode, nlohmann::json meta);
  // Marks every session left `capturing` (crash, SIGKILL) as incomplete, salvaging complete frames.
  // Returns the ids it recovered.
  // A session whose frames.tif.partial cannot be turned into frames.tif (full disk) keeps its
  // partial files and stays `capturing`; it is tried again on the next call.
  std::vector<std::string> recover();
  // The same for the named sessions only (those a failed finish left behind).
  std::vector<std::string> recover(const std::vector<std::string>& ids);
  // A session a failed finish left behind; recover_deferred() retries those (returns the recovered).
  void defer_recovery(const std::string& id);
  std::vector<std::string> recover_deferred();
  // A folder <data_dir>/NAME (0750), created when missing; refuses a symlink or a non-folder.
  std::filesystem::path ensure_dir(const std::string& name) const;
  // Rewrites the session's status and status_reason (and `extra` keys) in meta.json, atomically.
  void mark(const std::string& id, const std::string& status, const std::string& reason,
            const nlohmann::json& extra = nlohmann::json::object());
  // meta.json of a session, read without following symlinks.
  nlohmann::json read_meta(const std::string& id) const;
  // True while a SessionWriter of this session exists (its capture is running).
  bool is_open(const std::string& id) const;

  nlohmann::json list(std::size_t limit) const;
  nlohmann::json describe(const std::string& id) const;
  // Reads [offset, offset+length) of a file inside the session. Refuses anything outside it.
  nlohmann::json read(const std::string& id, const std::string& file, std::uint64_t offset,
                      std::size_t length) const;
  void remove(const std::string& id, const std::string& active_id);
  // Folder of a session id; throws SessionError(not_found / invalid_path).
  std::filesystem::path path_of(const std::string& id) const;
  // Free space of the data dir in MiB.
  double free_mb() const;

 private:
  bool recover_dir(const std::filesystem::path& dir);
  // A meta.json still saying "capturing" for a session no capture is writing is reported as
  // incomplete (the capture was cut off; recovery rewrites the file at the next capture or start).
  nlohmann::json truthful(const std::string& id, nlohmann::json meta) const;
  std::filesystem::path root_;
  mutable std::mutex m_;
  unsigned seq_ = 0;
  std::vector<std::string> deferred_;
  std::set<std::string> open_;
  mutable std::mutex meta_m_;  // serialises mark()'s read-modify-write of meta.json
};

nlohmann::json read_json_file(const std::filesystem::path& file);

}  // namespace psfcam::daemon
