#include "psfcam/daemon/session_store.hpp"

#include <spdlog/spdlog.h>
#include <sys/stat.h>
#include <sys/statvfs.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cstdint>
#include <ctime>
#include <sstream>
#include <tuple>

#include "psfcam/imageio/confined.hpp"
#include "psfcam/proto/protocol.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;

namespace {

std::string utc_now_iso() {
  const auto now = std::chrono::system_clock::now();
  const std::time_t t = std::chrono::system_clock::to_time_t(now);
  const auto ms =
      std::chrono::duration_cast<std::chrono::milliseconds>(now.time_since_epoch()).count() % 1000;
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[64];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%S", &tm);
  char out[80];
  std::snprintf(out, sizeof out, "%s.%03lldZ", buf, static_cast<long long>(ms));
  return out;
}

std::string stamp_now() {
  const std::time_t t = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y%m%d-%H%M%S", &tm);
  return buf;
}

// A session id is a single path component of safe characters.
bool valid_id(const std::string& id) {
  if (id.empty() || id.size() > 128 || id == "." || id == "..") return false;
  return std::all_of(id.begin(), id.end(),
                     [](unsigned char c) { return std::isalnum(c) || c == '-' || c == '_' || c == '.'; });
}

const char* kTimestampNotes[][2] = {
    {"sensor_timestamp_ns", "camera clock, start of exposure"},
    {"host_monotonic_ns", "host CLOCK_MONOTONIC when the frame buffer reached the host"},
    {"host_realtime_ns", "host CLOCK_REALTIME at the same instant as host_monotonic_ns"},
};

}  // namespace

nlohmann::json read_json_file(const fs::path& file) {
  std::ifstream in(file);
  if (!in) throw SessionError(SessionError::Kind::not_found, "file", file.string() + ": cannot be read");
  nlohmann::json j = nlohmann::json::parse(in, nullptr, false);
  if (j.is_discarded())
    throw SessionError(SessionError::Kind::io, "file", file.string() + ": not valid JSON");
  return j;
}

SessionWriter::SessionWriter(fs::path dir, nlohmann::json meta)
    : dir_(std::move(dir)), meta_(std::move(meta)) {
  id_ = dir_.filename().string();
  meta_["format"] = "psfcam-session/1";
  meta_["session"] = id_;
  meta_["status"] = "capturing";
  meta_["status_reason"] = "";
  meta_["created_realtime"] = utc_now_iso();
  nlohmann::json notes = nlohmann::json::object();
  for (const auto& n : kTimestampNotes) notes[n[0]] = n[1];
  meta_["timestamps"] = notes;
  meta_["frames"] = nlohmann::json::array();
  write_meta();
  tiff_ = std::make_unique<imageio::TiffAppender>(dir_ / "frames.tif", "psfcam session " + id_);
  jsonl_.open(dir_ / "frames.jsonl.partial", std::ios::out | std::ios::trunc);
  if (!jsonl_)
    throw SessionError(SessionError::Kind::io, "data_dir",
                       "cannot write " + (dir_ / "frames.jsonl.partial").string());
}

SessionWriter::~SessionWriter() {
  if (!finished_) {
    try {
      finish("incomplete", "capture ended without finishing its session", nlohmann::json::object());
    } catch (...) {
    }
  }
  if (on_closed_) on_closed_();
}

void SessionWriter::add_frame(const cv::Mat& image16, const nlohmann::json& record) {
  tiff_->append(image16);
  jsonl_ << record.dump() << '\n';
  jsonl_.flush();
  if (!jsonl_) throw imageio::ImageIoError(dir_ / "frames.jsonl.partial", "write failed (disk full?)");
  records_.push_back(record);
}

std::uint64_t SessionWriter::bytes_written() const { return tiff_ ? tiff_->bytes_written() : 0; }

void SessionWriter::write_meta() { imageio::atomic_write(dir_ / "meta.json", meta_.dump(2) + "\n"); }

nlohmann::json SessionWriter::finished_meta(const std::string& status, const std::string& reason,
                                            const nlohmann::json& extra) const {
  nlohmann::json meta = meta_;
  meta["frames"] = records_;
  // A stack with no page is removed by finish(): the session then failed.
  meta["status"] = tiff_ && tiff_->pages() == 0 && status == "complete" ? "failed" : status;
  meta["status_reason"] = reason;
  meta["finished_realtime"] = utc_now_iso();
  for (const auto& [k, v] : extra.items()) meta[k] = v;
  return meta;
}

void SessionWriter::finish(const std::string& status, const std::string& reason,
                           const nlohmann::json& extra) {
  if (finished_) return;
  finished_ = true;
  nlohmann::json final_meta = finished_meta(status, reason, extra);
  if (tiff_ && tiff_->pages() > 0) {
    try {
      tiff_->finish();
    } catch (const imageio::ImageIoError&) {
      // A half-written page (full disk): meta.json keeps saying "capturing" and the partial files
      // stay, so SessionStore::recover salvages the complete pages with their records.
      jsonl_.close();
      throw;
    }
  } else if (tiff_) {
    tiff_.reset();
    std::error_code ec;
    fs::remove(imageio::TiffAppender::partial_path(dir_ / "frames.tif"), ec);
  }
  jsonl_.close();
  meta_ = std::move(final_meta);
  // The per-frame records leave frames.jsonl.partial only once meta.json holds them: on a full disk
  // write_meta throws, meta.json still says "capturing" and the partial files are recovered later.
  write_meta();
  std::error_code ec;
  fs::remove(dir_ / "frames.jsonl.partial", ec);
}

namespace {

// The data dir and its folders are 0750 (owner psfcam, group readers): tightened when the daemon
// owns a folder that is wider, left alone when it does not own it.
void restrict_dir(const fs::path& dir) {
  struct stat st {};
  if (::lstat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode) || st.st_uid != ::geteuid()) return;
  if ((st.st_mode & 07777) != kDataDirMode) ::chmod(dir.c_str(), kDataDirMode);
}

}  // namespace

SessionStore::SessionStore(fs::path data_dir) : root_(std::move(data_dir)) {
  std::error_code ec;
  fs::create_directories(root_ / "sessions", ec);
  if (ec)
    throw SessionError(SessionError::Kind::io, "data_dir",
                       "cannot create " + (root_ / "sessions").string() + ": " + ec.message());
  restrict_dir(root_);
  restrict_dir(root_ / "sessions");
}

fs::path SessionStore::ensure_dir(const std::string& name) const {
  const fs::path dir = root_ / name;
  if (::mkdir(dir.c_str(), kDataDirMode) != 0 && errno != EEXIST)
    throw SessionError(SessionError::Kind::io, "data_dir", "cannot create " + dir.string());
  struct stat st {};
  if (::lstat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode))
    throw SessionError(SessionError::Kind::io, "data_dir",
                       dir.string() + " is not a folder (a symlink is refused)");
  restrict_dir(dir);
  return dir;
}

std::unique_ptr<SessionWriter> SessionStore::create(const std::string& mode, nlohmann::json meta) {
  std::lock_guard lk(m_);
  fs::path dir;
  for (int attempt = 0; attempt < 10000; ++attempt) {
    char seq[16];
    std::snprintf(seq, sizeof seq, "%04u", ++seq_);
    dir = root_ / "sessions" / (stamp_now() + "-" + mode + "-" + seq);
    std::error_code ec;
    if (fs::create_directory(dir, ec)) break;
    if (ec)
      throw SessionError(SessionError::Kind::io, "data_dir",
                         "cannot create " + dir.string() + ": " + ec.message());
  }
  meta["mode"] = mode;
  const std::string id = dir.filename().string();
  auto writer = std::make_unique<SessionWriter>(dir, std::move(meta));
  open_.insert(id);
  writer->on_closed_ = [this, id] {
    std::lock_guard lk(m_);
    open_.erase(id);
  };
  return writer;
}

bool SessionStore::is_open(const std::string& id) const {
  std::lock_guard lk(m_);
  return open_.count(id) > 0;
}

nlohmann::json SessionStore::truthful(const std::string& id, nlohmann::json meta) const {
  if (meta.value("status", "") == "capturing" && !is_open(id)) {
    meta["status"] = "incomplete";
    meta["status_reason"] = "the capture was cut off; its frames are recovered at the next capture or start";
  }
  return meta;
}

nlohmann::json SessionStore::read_meta(const std::string& id) const {
  std::string text;
  try {
    text = imageio::read_file_confined(root_ / "sessions", id + "/meta.json", kMaxMetaBytes);
  } catch (const imageio::NotFound&) {
    throw SessionError(SessionError::Kind::not_found, "session", "session '" + id + "' has no meta.json");
  } catch (const std::length_error& e) {
    throw SessionError(SessionError::Kind::io, "session", "session '" + id + "': meta.json: " + e.what());
  }
  nlohmann::json j = nlohmann::json::parse(text, nullptr, false);
  if (j.is_discarded())
    throw SessionError(SessionError::Kind::io, "session",
                       "session '" + id + "': meta.json is not valid JSON");
  return j;
}

void SessionStore::mark(const std::string& id, const std::string& status, const std::string& reason,
                        const nlohmann::json& extra) {
  const fs::path dir = path_of(id);
  std::lock_guard lk(meta_m_);
  nlohmann::json meta = read_meta(id);
  for (const auto& [k, v] : extra.items()) meta[k] = v;
  meta["status"] = status;
  meta["status_reason"] = reason;
  imageio::atomic_write(dir / "meta.json", meta.dump(2) + "\n");
}

std::vector<std::string> SessionStore::recover() {
  std::vector<std::string> recovered;
  std::error_code ec;
  for (const auto& entry : fs::directory_iterator(root_ / "sessions", ec)) {
    if (entry.is_symlink() || !entry.is_directory()) continue;
    try {
      if (recover_dir(entry.path())) recovered.push_back(entry.path().filename().string());
    } catch (const std::exception& e) {
      // Most likely a full disk: the session keeps its partial files and is tried again next time.
      spdlog::warn("session {}: recovery postponed: {}", entry.path().filename().string(), e.what());
    }
  }
  return recovered;
}

std::vector<std::string> SessionStore::recover(const std::vector<std::string>& ids) {
  std::vector<std::string> recovered;
  for (const auto& id : ids) {
    if (!valid_id(id) || fs::is_symlink(root_ / "sessions" / id)) continue;
    try {
      if (recover_dir(root_ / "sessions" / id)) recovered.push_back(id);
    } catch (const std::exception& e) {
      spdlog::warn("session {}: recovery postponed: {}", id, e.what());
    }
  }
  return recovered;
}

void SessionStore::defer_recovery(const std::string& id) {
  std::lock_guard lk(m_);
  if (std::find(deferred_.begin(), deferred_.end(), id) == deferred_.end()) deferred_.push_back(id);
}

std::vector<std::string> SessionStore::recover_deferred() {
  std::vector<std::string> ids;
  {
    std::lock_guard lk(m_);
    ids.swap(deferred_);
  }
  if (ids.empty()) return ids;
  const auto done = recover(ids);
  std::lock_guard lk(m_);
  for (const auto& id : ids)
    if (std::find(done.begin(), done.end(), id) == done.end()) deferred_.push_back(id);
  return done;
}

bool SessionStore::recover_dir(const fs::path& dir) {
  const fs::path meta_path = dir / "meta.json";
  nlohmann::json meta;
  try {
    meta = read_json_file(meta_path);
  } catch (const SessionError&) {
    return false;  // not a session folder (or meta.json never written): leave it alone
  }
  if (meta.value("status", "") != "capturing") return false;
  // Salvage frames: complete pages of frames.tif.partial and their frames.jsonl records.
  std::vector<nlohmann::json> records;
  {
    std::ifstream jl(dir / "frames.jsonl.partial");
    std::string line;
    while (std::getline(jl, line)) {
      nlohmann::json r = nlohmann::json::parse(line, nullptr, false);
      if (r.is_discarded()) break;  // a torn last line
      records.push_back(r);
    }
  }
  // The frames are in frames.tif.partial (cut off while appending) or, when meta.json could not be
  // written after frames.tif was finalised (full disk), in frames.tif.
  const fs::path final_tif = dir / "frames.tif";
  const fs::path partial = imageio::TiffAppender::partial_path(final_tif);
  const fs::path source = fs::exists(partial) ? partial : final_tif;
  std::size_t pages = 0;
  if (fs::exists(source)) {
    // The pages that read back whole and have their record; the file is kept in place (no copy,
    // no extra space on a full disk) and sealed after the last of them, so a page cut off before
    // its directory reached the disk leaves no dangling next-page offset behind.
    pages = std::min(imageio::readable_tiff_pages(source), records.size());
    if (pages > 0) {
      imageio::seal_tiff(source, pages);  // throws on a full disk: tried again later
      if (source == partial) fs::rename(partial, final_tif);
    }
  }
  records.resize(std::min(records.size(), pages));
  meta["frames"] = records;
  meta["status"] = pages > 0 ? "incomplete" : "failed";
  meta["status_reason"] = "the capture was cut off (daemon stopped or disk full); " + std::to_string(pages) +
                          " frame(s) recovered";
  if (meta.contains("counters")) meta["counters"]["saved"] = pages;
  imageio::atomic_write(meta_path, meta.dump(2) + "\n");
  std::error_code ec;
  fs::remove(partial, ec);
  fs::remove(dir / "frames.jsonl.partial", ec);
  return true;
}

fs::path SessionStore::path_of(const std::string& id) const {
  if (!valid_id(id))
    throw SessionError(SessionError::Kind::invalid_path, "session",
                       "session: '" + id + "' is not a session id");
  fs::path dir = root_ / "sessions" / id;
  // A symlink is never a session folder (it could point anywhere): the same error as a missing one.
  std::error_code ec;
  if (!fs::is_directory(fs::symlink_status(dir, ec)))
    throw SessionError(SessionError::Kind::not_found, "session", "no session '" + id + "'");
  return dir;
}

nlohmann::json SessionStore::list(std::size_t limit) const {
  std::vector<std::pair<std::string, nlohmann::json>> rows;
  std::error_code ec;
  for (const auto& entry : fs::directory_iterator(root_ / "sessions", ec)) {
    if (entry.is_symlink() || !entry.is_directory()) continue;
    const std::string id = entry.path().filename().string();
    nlohmann::json meta;
    try {
      meta = truthful(id, read_meta(id));
    } catch (const SessionError&) {
      continue;
    }
    std::uint64_t bytes = 0;
    for (const auto& f : fs::directory_iterator(entry.path(), ec))
      if (f.is_regular_file() && !f.is_symlink()) bytes += f.file_size();
    rows.emplace_back(entry.path().filename().string(),
                      nlohmann::json{{"session", entry.path().filename().string()},
                                     {"mode", meta.value("mode", "")},
                                     {"status", meta.value("status", "")},
                                     {"created", meta.value("created_realtime", "")},
                                     {"frames", meta.contains("frames") ? meta["frames"].size() : 0},
                                     {"bytes", bytes}});
  }
  // Newest first. A folder is "<stamp>-<mode>-<seq>": two sessions made in the same second order by
  // their sequence number, not by the mode's name.
  const auto key = [](const std::string& id) {
    const auto dash = id.rfind('-');
    const std::string stamp = id.substr(0, std::min<std::size_t>(15, id.size()));
    const std::string seq = dash == std::string::npos ? std::string() : id.substr(dash + 1);
    return std::make_tuple(stamp, seq.size(), seq, id);
  };
  std::sort(rows.begin(), rows.end(),
            [&](const auto& a, const auto& b) { return key(a.first) > key(b.first); });
  nlohmann::json out = nlohmann::json::array();
  for (std::size_t i = 0; i < rows.size() && i < limit; ++i) out.push_back(rows[i].second);
  return out;
}

nlohmann::json SessionStore::describe(const std::string& id) const {
  const fs::path dir = path_of(id);
  nlohmann::json files = nlohmann::json::array();
  std::error_code ec;
  std::vector<fs::path> paths;
  for (const auto& f : fs::recursive_directory_iterator(dir, ec))
    if (!f.is_symlink() && f.is_regular_file()) paths.push_back(f.path());
  std::sort(paths.begin(), paths.end());
  for (const auto& p : paths)
    files.push_back({{"name", fs::relative(p, dir).string()}, {"bytes", fs::file_size(p, ec)}});
  return {{"session", id}, {"path", dir.string()}, {"meta", truthful(id, read_meta(id))}, {"files", files}};
}

nlohmann::json SessionStore::read(const std::string& id, const std::string& file, std::uint64_t offset,
                                  std::size_t length) const {
  path_of(id);
  const auto rel = imageio::plain_relative(file);
  if (!rel)
    throw SessionError(SessionError::Kind::invalid_path, "file",
                       "file: must be a plain path relative to the session");
  // Opened below the session folder without following any symlink; a FIFO or device is refused
  // like a missing file.
  std::uint64_t size = 0;
  imageio::Fd fd;
  try {
    fd = imageio::open_file_confined(root_ / "sessions", id + "/" + rel->string(), UINT64_MAX, size);
  } catch (const imageio::NotFound&) {
    throw SessionError(SessionError::Kind::not_found, "file",
                       "file: no file '" + file + "' in session " + id);
  }
  if (offset > size)
    throw SessionError(SessionError::Kind::invalid_path, "offset",
                       "offset: beyond the end of the file (" + std::to_string(size) + " bytes)");
  std::string data(static_cast<std::size_t>(std::min<std::uint64_t>(length, size - offset)), '\0');
  std::size_t done = 0;
  while (done < data.size()) {
    const ssize_t n =
        ::pread(fd.get(), data.data() + done, data.size() - done, static_cast<off_t>(offset + done));
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;
    done += static_cast<std::size_t>(n);
  }
  data.resize(done);
  return {{"data", proto::base64_encode(data)},
          {"offset", offset},
          {"length", data.size()},
          {"size", size},
          {"eof", offset + data.size() >= size}};
}

void SessionStore::remove(const std::string& id, const std::string& active_id) {
  const fs::path dir = path_of(id);
  if (id == active_id)
    throw SessionError(SessionError::Kind::busy, "session", "session '" + id + "' is being captured");
  std::error_code ec;
  fs::remove_all(dir, ec);
  if (ec)
    throw SessionError(SessionError::Kind::io, "session",
                       "cannot delete " + dir.string() + ": " + ec.message());
}

double SessionStore::free_mb() const {
  struct statvfs s {};
  if (::statvfs(root_.c_str(), &s) != 0) return 0;
  return static_cast<double>(s.f_bavail) * static_cast<double>(s.f_frsize) / (1024.0 * 1024.0);
}

}  // namespace psfcam::daemon
