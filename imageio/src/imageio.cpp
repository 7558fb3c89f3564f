#include "psfcam/imageio/imageio.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <tiffio.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <fstream>
#include <opencv2/imgproc.hpp>
#include <vector>

namespace psfcam::imageio {
namespace fs = std::filesystem;
namespace {

void fsync_path(const fs::path& p, bool directory) {
  const int fd = ::open(p.c_str(), directory ? (O_RDONLY | O_DIRECTORY) : O_RDONLY);
  if (fd < 0) return;
  ::fsync(fd);
  ::close(fd);
}

fs::path temp_path_for(const fs::path& path) {
  return path.parent_path() / ("." + path.filename().string() + ".tmp" + std::to_string(::getpid()));
}

void commit_rename(const fs::path& tmp, const fs::path& path) {
  fsync_path(tmp, false);
  std::error_code ec;
  fs::rename(tmp, path, ec);
  if (ec) {
    fs::remove(tmp, ec);
    throw ImageIoError(path, "rename failed: " + ec.message());
  }
  fsync_path(path.parent_path().empty() ? fs::path(".") : path.parent_path(), true);
}

// libtiff reports through global handlers; keep the last message so errors can name it.
thread_local std::string g_tiff_error;
void tiff_error_handler(const char* module, const char* fmt, va_list ap) {
  char buf[512];
  std::vsnprintf(buf, sizeof buf, fmt, ap);
  g_tiff_error = std::string(module ? module : "tiff") + ": " + buf;
}
void tiff_warning_handler(const char*, const char*, va_list) {}
struct TiffHandlers {
  TiffHandlers() {
    TIFFSetErrorHandler(tiff_error_handler);
    TIFFSetWarningHandler(tiff_warning_handler);
  }
};
const TiffHandlers g_handlers;

void check_page_type(const fs::path& path, const cv::Mat& m) {
  const int t = m.type();
  if (t != CV_8UC1 && t != CV_16UC1 && t != CV_32FC1 && t != CV_8UC3 && t != CV_16UC3)
    throw ImageIoError(path, "unsupported image type " + cv::typeToString(t) +
                                 " (expected 8/16-bit grey or RGB, or 32-bit float grey)");
  if (m.empty()) throw ImageIoError(path, "empty image");
}

void write_page(TIFF* tif, const fs::path& path, const cv::Mat& page, const std::string& description,
                bool first, int page_index) {
  check_page_type(path, page);
  const int channels = page.channels();
  const int depth = page.depth();
  const int bits = depth == CV_8U ? 8 : depth == CV_16U ? 16 : 32;
  TIFFSetField(tif, TIFFTAG_IMAGEWIDTH, static_cast<uint32_t>(page.cols));
  TIFFSetField(tif, TIFFTAG_IMAGELENGTH, static_cast<uint32_t>(page.rows));
  TIFFSetField(tif, TIFFTAG_SAMPLESPERPIXEL, static_cast<uint16_t>(channels));
  TIFFSetField(tif, TIFFTAG_BITSPERSAMPLE, static_cast<uint16_t>(bits));
  TIFFSetField(tif, TIFFTAG_SAMPLEFORMAT,
               static_cast<uint16_t>(depth == CV_32F ? SAMPLEFORMAT_IEEEFP : SAMPLEFORMAT_UINT));
  TIFFSetField(tif, TIFFTAG_PHOTOMETRIC,
               static_cast<uint16_t>(channels == 3 ? PHOTOMETRIC_RGB : PHOTOMETRIC_MINISBLACK));
  TIFFSetField(tif, TIFFTAG_PLANARCONFIG, static_cast<uint16_t>(PLANARCONFIG_CONTIG));
  TIFFSetField(tif, TIFFTAG_COMPRESSION, static_cast<uint16_t>(COMPRESSION_NONE));
  TIFFSetField(tif, TIFFTAG_ROWSPERSTRIP,
               static_cast<uint32_t>(std::max(1, 65536 / static_cast<int>(page.step[0]))));
  TIFFSetField(tif, TIFFTAG_SUBFILETYPE, static_cast<uint32_t>(0));
  TIFFSetField(tif, TIFFTAG_PAGENUMBER, static_cast<uint16_t>(page_index), static_cast<uint16_t>(0));
  if (first && !description.empty()) TIFFSetField(tif, TIFFTAG_IMAGEDESCRIPTION, description.c_str());
  cv::Mat rgb;
  const cv::Mat* src = &page;
  if (channels == 3) {
    cv::cvtColor(page, rgb, cv::COLOR_BGR2RGB);
    src = &rgb;
  }
  for (int y = 0; y < src->rows; ++y) {
    if (TIFFWriteScanline(tif, const_cast<uchar*>(src->ptr(y)), static_cast<uint32_t>(y), 0) < 0)
      throw ImageIoError(path, "write failed (disk full?): " + g_tiff_error);
  }
  if (!TIFFWriteDirectory(tif)) throw ImageIoError(path, "write failed (disk full?): " + g_tiff_error);
}

// Large stacks (> 2 GiB) need BigTIFF; Fiji and tifffile read both.
const char* tiff_mode_for(std::uint64_t bytes) { return bytes > (std::uint64_t{1} << 31) ? "w8" : "w"; }

}  // namespace

void atomic_write(const fs::path& path, const std::string& content) {
  const fs::path tmp = temp_path_for(path);
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) throw ImageIoError(path, std::string("cannot create: ") + std::strerror(errno));
  std::size_t done = 0;
  while (done < content.size()) {
    const ssize_t n = ::write(fd, content.data() + done, content.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      const int err = errno;
      ::close(fd);
      ::unlink(tmp.c_str());
      throw ImageIoError(path, std::string("write failed: ") + std::strerror(err));
    }
    done += static_cast<std::size_t>(n);
  }
  if (::fsync(fd) != 0 || ::close(fd) != 0) {
    const int err = errno;
    ::unlink(tmp.c_str());
    throw ImageIoError(path, std::string("write failed: ") + std::strerror(err));
  }
  commit_rename(tmp, path);
}

namespace {

// The libtiff open mode for these pages (tiff_mode_for); none is an error.
const char* tiff_mode_for_pages(const fs::path& name, const std::vector<cv::Mat>& pages) {
  if (pages.empty()) throw ImageIoError(name, "no pages to write");
  std::uint64_t bytes = 0;
  for (const auto& p : pages) bytes += p.total() * p.elemSize();
  return tiff_mode_for(bytes);
}

// Every page into an open TIFF (file or memory), each of page 0's size and type.
void write_pages(TIFF* tif, const fs::path& name, const std::vector<cv::Mat>& pages,
                 const std::string& description) {
  for (std::size_t i = 0; i < pages.size(); ++i) {
    if (pages[i].size() != pages[0].size() || pages[i].type() != pages[0].type())
      throw ImageIoError(name, "page " + std::to_string(i) + " differs in size or type from page 0");
    write_page(tif, name, pages[i], description, i == 0, static_cast<int>(i));
  }
}

}  // namespace

void write_tiff(const fs::path& path, const std::vector<cv::Mat>& pages, const std::string& description) {
  const char* mode = tiff_mode_for_pages(path, pages);
  const fs::path tmp = temp_path_for(path);
  TIFF* tif = TIFFOpen(tmp.c_str(), mode);
  if (!tif) throw ImageIoError(path, "cannot create: " + g_tiff_error);
  try {
    write_pages(tif, path, pages, description);
  } catch (...) {
    TIFFClose(tif);
    std::error_code ec;
    fs::remove(tmp, ec);
    throw;
  }
  TIFFClose(tif);
  commit_rename(tmp, path);
}

namespace {

// A growing in-memory file for TIFFClientOpen (write side; reads serve what was written).
struct MemoryTiff {
  std::string data;
  std::uint64_t pos = 0;
};

tmsize_t mem_read(thandle_t h, void* buf, tmsize_t n) {
  auto* m = static_cast<MemoryTiff*>(h);
  if (m->pos >= m->data.size()) return 0;
  const auto k =
      static_cast<tmsize_t>(std::min<std::uint64_t>(static_cast<std::uint64_t>(n), m->data.size() - m->pos));
  std::memcpy(buf, m->data.data() + m->pos, static_cast<std::size_t>(k));
  m->pos += static_cast<std::uint64_t>(k);
  return k;
}

tmsize_t mem_write(thandle_t h, void* buf, tmsize_t n) {
  auto* m = static_cast<MemoryTiff*>(h);
  try {
    const std::uint64_t end = m->pos + static_cast<std::uint64_t>(n);
    if (end > m->data.size()) m->data.resize(static_cast<std::size_t>(end));
  } catch (const std::bad_alloc&) {
    return 0;
  }
  std::memcpy(m->data.data() + m->pos, buf, static_cast<std::size_t>(n));
  m->pos += static_cast<std::uint64_t>(n);
  return n;
}

toff_t mem_seek(thandle_t h, toff_t off, int whence) {
  auto* m = static_cast<MemoryTiff*>(h);
  const std::uint64_t base = whence == SEEK_CUR ? m->pos : whence == SEEK_END ? m->data.size() : 0;
  m->pos = base + off;
  return m->pos;
}

int mem_close(thandle_t) { return 0; }
toff_t mem_size(thandle_t h) { return static_cast<MemoryTiff*>(h)->data.size(); }
int mem_map(thandle_t, void**, toff_t*) { return 0; }
void mem_unmap(thandle_t, void*, toff_t) {}

}  // namespace

std::string encode_tiff(const std::vector<cv::Mat>& pages, const std::string& description) {
  const fs::path name("(TIFF in memory)");
  const char* mode = tiff_mode_for_pages(name, pages);
  MemoryTiff mem;
  TIFF* tif = TIFFClientOpen("memory", mode, &mem, mem_read, mem_write, mem_seek, mem_close, mem_size,
                             mem_map, mem_unmap);
  if (!tif) throw ImageIoError(name, "cannot create: " + g_tiff_error);
  try {
    write_pages(tif, name, pages, description);
  } catch (...) {
    TIFFClose(tif);
    throw;
  }
  TIFFClose(tif);
  return std::move(mem.data);
}

namespace {

// A page's pixels into `page` (rows of TIFFScanlineSize bytes). Stripped pages are decoded strip by
// strip straight into the image: TIFFReadScanline would decode each strip into libtiff's own buffer
// and copy it out row by row (a tenth of a sweep's load time). Tiled pages keep the scanline path,
// which refuses them with libtiff's message.
void read_rows(TIFF* tif, const fs::path& path, cv::Mat& page, std::size_t index) {
  g_tiff_error.clear();
  const auto h = static_cast<uint32_t>(page.rows);
  const auto line = static_cast<tmsize_t>(page.step[0]);
  uint32_t rows_per_strip = 0;
  if (!TIFFIsTiled(tif) && TIFFGetFieldDefaulted(tif, TIFFTAG_ROWSPERSTRIP, &rows_per_strip) &&
      rows_per_strip > 0) {
    const uint32_t rps = std::min(rows_per_strip, h);
    const uint32_t strips = (h + rps - 1) / rps;
    if (TIFFNumberOfStrips(tif) == strips) {
      for (uint32_t s = 0; s < strips; ++s) {
        const uint32_t y0 = s * rps, rows = std::min(rps, h - y0);
        const tmsize_t want = static_cast<tmsize_t>(rows) * line;
        if (TIFFReadEncodedStrip(tif, s, page.ptr(static_cast<int>(y0)), want) != want)
          throw ImageIoError(
              path, "page " + std::to_string(index) + " row " + std::to_string(y0) + ": " +
                        (g_tiff_error.empty() ? std::string("strip shorter than its rows") : g_tiff_error));
      }
      return;
    }
  }
  for (uint32_t y = 0; y < h; ++y) {
    if (TIFFReadScanline(tif, page.ptr(static_cast<int>(y)), y, 0) < 0)
      throw ImageIoError(path,
                         "page " + std::to_string(index) + " row " + std::to_string(y) + ": " + g_tiff_error);
  }
}

}  // namespace

namespace {

// Decodes the pages of `path` in order, handing each to `fn`; returns how many were handed over.
// With `allow_truncated`, a decoding error after at least one page ends the file there.
std::size_t for_each_tiff_page(const fs::path& path, bool allow_truncated,
                               const std::function<void(std::size_t, cv::Mat&)>& fn) {
  if (!fs::exists(path)) throw ImageIoError(path, "no such file");
  TIFF* tif = TIFFOpen(path.c_str(), "r");
  if (!tif) throw ImageIoError(path, "not a readable TIFF: " + g_tiff_error);
  std::size_t count = 0;
  try {
    do {
      uint32_t w = 0, h = 0;
      uint16_t spp = 1, bps = 8, fmt = SAMPLEFORMAT_UINT, planar = PLANARCONFIG_CONTIG, photometric = 1;
      TIFFGetField(tif, TIFFTAG_IMAGEWIDTH, &w);
      TIFFGetField(tif, TIFFTAG_IMAGELENGTH, &h);
      TIFFGetFieldDefaulted(tif, TIFFTAG_SAMPLESPERPIXEL, &spp);
      TIFFGetFieldDefaulted(tif, TIFFTAG_BITSPERSAMPLE, &bps);
      TIFFGetFieldDefaulted(tif, TIFFTAG_SAMPLEFORMAT, &fmt);
      TIFFGetFieldDefaulted(tif, TIFFTAG_PLANARCONFIG, &planar);
      TIFFGetFieldDefaulted(tif, TIFFTAG_PHOTOMETRIC, &photometric);
      if (w == 0 || h == 0 || w > 65536 || h > 65536)
        throw ImageIoError(path, "page " + std::to_string(count) + " has invalid size");
      int depth = -1;
      if (bps == 8 && fmt == SAMPLEFORMAT_UINT) depth = CV_8U;
      if (bps == 16 && fmt == SAMPLEFORMAT_UINT) depth = CV_16U;
      if (bps == 32 && fmt == SAMPLEFORMAT_IEEEFP) depth = CV_32F;
      if (depth < 0 || (spp != 1 && spp != 3 && spp != 4) || (spp > 1 && planar != PLANARCONFIG_CONTIG)) {
        // Anything else (palette, 1-bit, planar, YCbCr...) goes through libtiff's RGBA reader.
        cv::Mat rgba(static_cast<int>(h), static_cast<int>(w), CV_8UC4);
        if (!TIFFReadRGBAImageOriented(tif, w, h, reinterpret_cast<uint32_t*>(rgba.data), ORIENTATION_TOPLEFT,
                                       0))
          throw ImageIoError(path, "page " + std::to_string(count) + ": " + g_tiff_error);
        cv::Mat bgr;
        cv::cvtColor(rgba, bgr, cv::COLOR_RGBA2BGR);
        fn(count++, bgr);
        continue;
      }
      cv::Mat page(static_cast<int>(h), static_cast<int>(w), CV_MAKETYPE(depth, spp));
      const tmsize_t line = TIFFScanlineSize(tif);
      if (line != static_cast<tmsize_t>(page.step[0]))
        throw ImageIoError(path, "page " + std::to_string(count) + " has an unexpected row layout");
      read_rows(tif, path, page, count);
      if (photometric == PHOTOMETRIC_MINISWHITE && spp == 1 && depth != CV_32F) {
        cv::bitwise_not(page, page);
      }
      if (spp == 3) cv::cvtColor(page, page, cv::COLOR_RGB2BGR);
      if (spp == 4) cv::cvtColor(page, page, cv::COLOR_RGBA2BGR);
      fn(count++, page);
    } while (TIFFReadDirectory(tif));
  } catch (const ImageIoError&) {
    TIFFClose(tif);
    if (allow_truncated && count > 0) return count;
    throw;
  } catch (...) {
    TIFFClose(tif);
    throw;
  }
  TIFFClose(tif);
  return count;
}

}  // namespace

std::vector<cv::Mat> read_tiff(const fs::path& path, bool allow_truncated) {
  std::vector<cv::Mat> pages;
  for_each_tiff_page(path, allow_truncated, [&](std::size_t, cv::Mat& page) { pages.push_back(page); });
  return pages;
}

void read_tiff_pages(const fs::path& path, const std::function<void(std::size_t, cv::Mat&)>& page) {
  for_each_tiff_page(path, false, page);
}

TiffShape tiff_shape(const fs::path& path) {
  // A symlink or a FIFO is refused at once instead of followed or waited on.
  const int fd = ::open(path.c_str(), O_RDONLY | O_NOFOLLOW | O_NONBLOCK | O_CLOEXEC);
  struct stat st {};
  if (fd < 0 || ::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    if (fd >= 0) ::close(fd);
    throw ImageIoError(path, "not a regular file");
  }
  TIFF* tif = TIFFFdOpen(fd, path.c_str(), "r");  // TIFFClose closes fd; a failed open does not
  if (!tif) {
    ::close(fd);
    throw ImageIoError(path, "not a readable TIFF: " + g_tiff_error);
  }
  TiffShape s;
  do {
    uint32_t w = 0, h = 0;
    uint16_t spp = 1;
    TIFFGetField(tif, TIFFTAG_IMAGEWIDTH, &w);
    TIFFGetField(tif, TIFFTAG_IMAGELENGTH, &h);
    TIFFGetFieldDefaulted(tif, TIFFTAG_SAMPLESPERPIXEL, &spp);
    if (s.pages == 0) {
      s.width = static_cast<int>(std::min<uint32_t>(w, 1u << 30));
      s.height = static_cast<int>(std::min<uint32_t>(h, 1u << 30));
      s.channels = spp;
    }
    s.max_page_samples = std::max<std::uint64_t>(s.max_page_samples, std::uint64_t{w} * h * spp);
    ++s.pages;
  } while (TIFFReadDirectory(tif));
  TIFFClose(tif);
  return s;
}

std::size_t readable_tiff_pages(const fs::path& path) {
  TIFF* tif = TIFFOpen(path.c_str(), "r");
  if (!tif) return 0;
  std::size_t pages = 0;
  std::vector<unsigned char> row;
  do {
    const tmsize_t line = TIFFScanlineSize(tif);
    uint32_t h = 0;
    if (line <= 0 || !TIFFGetField(tif, TIFFTAG_IMAGELENGTH, &h) || h == 0) break;
    row.resize(static_cast<std::size_t>(line));
    bool whole = true;
    for (uint32_t y = 0; y < h && whole; ++y) whole = TIFFReadScanline(tif, row.data(), y, 0) >= 0;
    if (!whole) break;
    ++pages;
  } while (TIFFReadDirectory(tif));
  TIFFClose(tif);
  return pages;
}

void seal_tiff(const fs::path& path, std::size_t pages) {
  if (pages == 0) throw ImageIoError(path, "a TIFF keeps at least one page");
  TIFF* tif = TIFFOpen(path.c_str(), "r");
  if (!tif) throw ImageIoError(path, "not a readable TIFF: " + g_tiff_error);
  const bool ok = TIFFSetDirectory(tif, static_cast<tdir_t>(pages - 1)) == 1;
  const std::uint64_t ifd = TIFFCurrentDirOffset(tif);
  const bool big = TIFFIsBigTIFF(tif) != 0;
  TIFFClose(tif);
  if (!ok || ifd == 0) throw ImageIoError(path, "has no page " + std::to_string(pages - 1));
  // The directory: an entry count (2 bytes, BigTIFF 8), the entries (12 bytes, BigTIFF 20), then
  // the offset of the next directory (4 bytes, BigTIFF 8).
  const int fd = ::open(path.c_str(), O_RDWR | O_NOFOLLOW | O_CLOEXEC);
  if (fd < 0) throw ImageIoError(path, std::string("cannot open: ") + std::strerror(errno));
  unsigned char order[2] = {}, count_bytes[8] = {};
  const std::size_t count_size = big ? 8 : 2;
  bool done =
      ::pread(fd, order, 2, 0) == 2 &&
      ::pread(fd, count_bytes, count_size, static_cast<off_t>(ifd)) == static_cast<ssize_t>(count_size);
  const bool little = order[0] == 'I';  // "II": little-endian file, "MM": big-endian
  std::uint64_t count = 0;
  for (std::size_t i = 0; i < count_size; ++i)
    count = (count << 8) | count_bytes[little ? count_size - 1 - i : i];
  const std::uint64_t next_at = ifd + count_size + count * (big ? 20 : 12);
  const unsigned char zero[8] = {};
  done = done && ::pwrite(fd, zero, big ? 8 : 4, static_cast<off_t>(next_at)) == (big ? 8 : 4) &&
         ::fsync(fd) == 0;
  const int err = errno;
  ::close(fd);
  if (!done)
    throw ImageIoError(path,
                       std::string("cannot rewrite the last page's next offset: ") + std::strerror(err));
}

cv::Mat read_image(const fs::path& path) {
  if (!fs::exists(path)) throw ImageIoError(path, "no such file");
  std::string ext = path.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
  if (ext == ".tif" || ext == ".tiff") {
    auto pages = read_tiff(path);
    return pages.front();
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) throw ImageIoError(path, std::string("cannot open: ") + std::strerror(errno));
  // The format from the first bytes: a TIFF is read by libtiff from the file, a PNG or JPEG decoded
  // from memory.
  std::string bytes(8, '\0');
  in.read(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  bytes.resize(static_cast<std::size_t>(in.gcount()));
  if (is_tiff(bytes)) return read_tiff(path).front();
  const bool png = is_png(bytes), jpeg = is_jpeg(bytes);
  if (!png && !jpeg) throw ImageIoError(path, "not a PNG, JPEG or TIFF image (the formats read_image reads)");
  bytes.append(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  if (in.bad()) throw ImageIoError(path, "read failed");
  cv::Mat img = png ? decode_png(bytes, path) : decode_jpeg(bytes, path);
  if (img.channels() == 4) cv::cvtColor(img, img, cv::COLOR_BGRA2BGR);
  return img;
}

struct TiffAppender::Impl {
  TIFF* tif = nullptr;
  fs::path partial;
  std::string description;
  int fd = -1;
  bool broken = false;  // a page write failed part-way
};

fs::path TiffAppender::partial_path(const fs::path& path) { return fs::path(path.string() + ".partial"); }

TiffAppender::TiffAppender(const fs::path& path, const std::string& description)
    : impl_(std::make_unique<Impl>()), path_(path) {
  impl_->partial = partial_path(path);
  impl_->description = description;
  // BigTIFF: a long stack can pass 4 GiB and the final size is not known up front.
  impl_->tif = TIFFOpen(impl_->partial.c_str(), "w8");
  if (!impl_->tif) throw ImageIoError(path, "cannot create: " + g_tiff_error);
}

TiffAppender::~TiffAppender() {
  if (impl_ && impl_->tif) TIFFClose(impl_->tif);
}

void TiffAppender::append(const cv::Mat& page) {
  if (!impl_->tif) throw ImageIoError(path_, "already finished");
  if (impl_->broken) throw ImageIoError(path_, "an earlier page failed to write; no more pages are added");
  check_page_type(path_, page);
  // From here a failure leaves a half-written page: the file stays .partial (finish refuses).
  impl_->broken = true;
  write_page(impl_->tif, path_, page, impl_->description, pages_ == 0, static_cast<int>(pages_));
  // The flush is where a full disk shows: the page counts only once it is on disk.
  g_tiff_error.clear();
  if (TIFFFlush(impl_->tif) != 1)
    throw ImageIoError(path_, "writing page " + std::to_string(pages_) + " failed" +
                                  (g_tiff_error.empty() ? std::string() : ": " + g_tiff_error) +
                                  " (disk full?)");
  impl_->broken = false;
  ++pages_;
  bytes_ += page.total() * page.elemSize();
}

void TiffAppender::finish() {
  if (!impl_->tif) return;
  TIFFClose(impl_->tif);
  impl_->tif = nullptr;
  if (impl_->broken)
    throw ImageIoError(path_, "not finalised: its last page failed to write; " + impl_->partial.string() +
                                  " keeps the " + std::to_string(pages_) + " complete page(s)");
  commit_rename(impl_->partial, path_);
}

void write_png_preview(const fs::path& path, const cv::Mat& image, double lo, double hi, int colormap) {
  if (image.empty()) throw ImageIoError(path, "empty image");
  cv::Mat grey;
  if (image.channels() == 3) {
    cv::cvtColor(image, grey, cv::COLOR_BGR2GRAY);
  } else {
    grey = image;
  }
  cv::Mat f;
  grey.convertTo(f, CV_32F);
  cv::Mat finite = (f == f);  // false for NaN
  if (lo == hi) {
    std::vector<float> vals;
    vals.reserve(f.total());
    for (int y = 0; y < f.rows; ++y)
      for (int x = 0; x < f.cols; ++x)
        if (std::isfinite(f.at<float>(y, x))) vals.push_back(f.at<float>(y, x));
    if (vals.empty()) {
      lo = 0;
      hi = 1;
    } else {
      const auto q = [&](double p) {
        auto it = vals.begin() + static_cast<std::ptrdiff_t>(p * static_cast<double>(vals.size() - 1));
        std::nth_element(vals.begin(), it, vals.end());
        return static_cast<double>(*it);
      };
      lo = q(0.01);
      hi = q(0.99);
      if (hi <= lo) hi = lo + 1.0;
    }
  }
  cv::Mat u8;
  f.convertTo(u8, CV_8U, 255.0 / (hi - lo), -lo * 255.0 / (hi - lo));
  u8.setTo(0, ~finite);
  cv::Mat out = u8;
  if (colormap >= 0) {
    cv::applyColorMap(u8, out, colormap);
    out.setTo(cv::Scalar::all(0), ~finite);
  } else if (image.channels() == 3 && image.depth() == CV_8U) {
    out = image;
  }
  write_png(path, out);
}

}  // namespace psfcam::imageio
