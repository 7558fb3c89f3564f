#pragma once
// Files named by a client, opened only inside an allowed root: every component below the root is
// opened with openat(O_NOFOLLOW), so a symlink anywhere below the root is refused; the file must be
// a regular file (a FIFO or device is refused without blocking: the last open is O_NONBLOCK) no
// larger than the caller's limit, checked with fstat before anything is read. Every refusal is the
// same NotFound, whether the file is missing, outside the root, a symlink or not a regular file,
// so the error tells nothing about what exists outside the roots.
// Image headers are checked against a pixel limit before anything is decoded.

#include <cstdint>
#include <filesystem>
#include <opencv2/core.hpp>
#include <optional>
#include <stdexcept>
#include <string>

namespace psfcam::imageio {

class NotFound : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// `rel` split into plain components: empty when it is absolute, empty, or has a "." / ".."
// component or a NUL (such a name never reaches the file system).
std::optional<std::filesystem::path> plain_relative(const std::string& rel);

// An open file descriptor, closed on destruction.
class Fd {
 public:
  explicit Fd(int fd = -1) : fd_(fd) {}
  Fd(Fd&& o) noexcept : fd_(o.release()) {}
  Fd& operator=(Fd&& o) noexcept;
  Fd(const Fd&) = delete;
  Fd& operator=(const Fd&) = delete;
  ~Fd();
  int get() const { return fd_; }
  int release() {
    const int f = fd_;
    fd_ = -1;
    return f;
  }

 private:
  int fd_;
};

// Opens the directory `rel` (may be empty: the root itself) below `root`, no symlinks below root.
// Throws NotFound.
Fd open_dir_confined(const std::filesystem::path& root, const std::string& rel);

// Opens the regular file `rel` below `root` read-only (no symlinked component, S_ISREG, at most
// `max_bytes`). Returns the descriptor and sets `size`. Throws NotFound, or std::length_error when
// the file is larger than `max_bytes`.
Fd open_file_confined(const std::filesystem::path& root, const std::string& rel, std::uint64_t max_bytes,
                      std::uint64_t& size);

// The whole file, as open_file_confined opens it.
std::string read_file_confined(const std::filesystem::path& root, const std::string& rel,
                               std::uint64_t max_bytes);

// Width and height from a PNG's IHDR chunk; nullopt when `bytes` is not a PNG.
std::optional<cv::Size> png_size(const std::string& bytes);

// Decodes an in-memory PNG after checking its header: throws ImageIoError (naming `name`) when it
// is not a PNG or declares more than `max_pixels` pixels, then decode_png() (unchanged depth, BGR(A)).
cv::Mat decode_png_checked(const std::string& bytes, const std::string& name, std::uint64_t max_pixels);

}  // namespace psfcam::imageio
