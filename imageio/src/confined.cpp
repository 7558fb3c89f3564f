#include "psfcam/imageio/confined.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <vector>

#include "psfcam/imageio/imageio.hpp"

namespace psfcam::imageio {
namespace fs = std::filesystem;

namespace {

const char* kNotFound = "no such file in the allowed folders";

std::vector<std::string> components(const std::string& rel) {
  const auto p = plain_relative(rel);
  if (!p) throw NotFound(kNotFound);
  std::vector<std::string> out;
  for (const auto& c : *p) out.push_back(c.string());
  return out;
}

// Walks `parts` from the directory `dirfd`, each component opened with O_NOFOLLOW | O_DIRECTORY.
Fd walk_dirs(Fd dir, const std::vector<std::string>& parts, std::size_t count) {
  for (std::size_t i = 0; i < count; ++i) {
    Fd next(::openat(dir.get(), parts[i].c_str(), O_RDONLY | O_DIRECTORY | O_NOFOLLOW | O_CLOEXEC));
    if (next.get() < 0) throw NotFound(kNotFound);
    dir = std::move(next);
  }
  return dir;
}

Fd open_root(const fs::path& root) {
  Fd fd(::open(root.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC));
  if (fd.get() < 0) throw NotFound(kNotFound);
  return fd;
}

std::uint32_t be32(const unsigned char* p) {
  return (std::uint32_t{p[0]} << 24) | (std::uint32_t{p[1]} << 16) | (std::uint32_t{p[2]} << 8) | p[3];
}

}  // namespace

std::optional<fs::path> plain_relative(const std::string& rel) {
  if (rel.empty() || rel.find('\0') != std::string::npos) return std::nullopt;
  const fs::path p(rel);
  if (p.is_absolute()) return std::nullopt;
  fs::path out;
  for (const auto& c : p) {
    const std::string s = c.string();
    if (s.empty()) continue;  // a trailing '/'
    if (s == "." || s == "..") return std::nullopt;
    out /= c;
  }
  if (out.empty()) return std::nullopt;
  return out;
}

Fd& Fd::operator=(Fd&& o) noexcept {
  if (this != &o) {
    if (fd_ >= 0) ::close(fd_);
    fd_ = o.release();
  }
  return *this;
}

Fd::~Fd() {
  if (fd_ >= 0) ::close(fd_);
}

Fd open_dir_confined(const fs::path& root, const std::string& rel) {
  Fd dir = open_root(root);
  if (rel.empty()) return dir;
  const auto parts = components(rel);
  return walk_dirs(std::move(dir), parts, parts.size());
}

Fd open_file_confined(const fs::path& root, const std::string& rel, std::uint64_t max_bytes,
                      std::uint64_t& size) {
  const auto parts = components(rel);
  Fd dir = walk_dirs(open_root(root), parts, parts.size() - 1);
  // O_NONBLOCK: opening a FIFO must not wait for a writer; it is refused by the S_ISREG check.
  Fd fd(::openat(dir.get(), parts.back().c_str(), O_RDONLY | O_NOFOLLOW | O_NONBLOCK | O_NOCTTY | O_CLOEXEC));
  if (fd.get() < 0) throw NotFound(kNotFound);
  struct stat st {};
  if (::fstat(fd.get(), &st) != 0 || !S_ISREG(st.st_mode)) throw NotFound(kNotFound);
  size = static_cast<std::uint64_t>(st.st_size);
  if (size > max_bytes)
    throw std::length_error("the file has " + std::to_string(size) + " bytes, more than the " +
                            std::to_string(max_bytes) + " allowed");
  const int flags = ::fcntl(fd.get(), F_GETFL);
  if (flags >= 0) ::fcntl(fd.get(), F_SETFL, flags & ~O_NONBLOCK);
  return fd;
}

std::string read_file_confined(const fs::path& root, const std::string& rel, std::uint64_t max_bytes) {
  std::uint64_t size = 0;
  const Fd fd = open_file_confined(root, rel, max_bytes, size);
  std::string data(static_cast<std::size_t>(size), '\0');
  std::size_t done = 0;
  while (done < data.size()) {
    const ssize_t n = ::pread(fd.get(), data.data() + done, data.size() - done, static_cast<off_t>(done));
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;  // shrank meanwhile: what was read
    done += static_cast<std::size_t>(n);
  }
  data.resize(done);
  return data;
}

std::optional<cv::Size> png_size(const std::string& bytes) {
  // Signature (8 bytes), then the IHDR chunk: length (4), "IHDR", width (4), height (4), big endian.
  static const unsigned char kSig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  if (bytes.size() < 24) return std::nullopt;
  const auto* b = reinterpret_cast<const unsigned char*>(bytes.data());
  for (int i = 0; i < 8; ++i)
    if (b[i] != kSig[i]) return std::nullopt;
  if (bytes.compare(12, 4, "IHDR") != 0) return std::nullopt;
  const std::uint32_t w = be32(b + 16), h = be32(b + 20);
  if (w > 0x7fffffffu || h > 0x7fffffffu) return cv::Size(-1, -1);
  return cv::Size(static_cast<int>(w), static_cast<int>(h));
}

cv::Mat decode_png_checked(const std::string& bytes, const std::string& name, std::uint64_t max_pixels) {
  const auto size = png_size(bytes);
  if (!size) throw ImageIoError(name, "not a PNG image");
  if (size->width <= 0 || size->height <= 0 ||
      static_cast<std::uint64_t>(size->width) * static_cast<std::uint64_t>(size->height) > max_pixels)
    throw ImageIoError(name, "the image declares " + std::to_string(size->width) + " x " +
                                 std::to_string(size->height) + " pixels, more than the " +
                                 std::to_string(max_pixels) + " allowed");
  return decode_png(bytes, name);
}

}  // namespace psfcam::imageio
