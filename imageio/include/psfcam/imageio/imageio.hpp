#pragma once
// Image files: multi-page TIFF (16-bit and float32) through libtiff, PNG through libpng, JPEG
// through libjpeg (OpenCV's imgcodecs is not used: see README.md), PNG previews, and atomic file
// replacement (temp file, fsync, rename, fsync of the folder). Files open in Fiji, tifffile/PIL and
// OpenCV without special readers.

#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <opencv2/core.hpp>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

namespace psfcam::imageio {

class ImageIoError : public std::runtime_error {
 public:
  ImageIoError(const std::filesystem::path& path, const std::string& what)
      : std::runtime_error(path.string() + ": " + what), path_(path) {}
  const std::filesystem::path& path() const { return path_; }

 private:
  std::filesystem::path path_;
};

// Write `content` to `path` atomically (the old file, if any, stays until the new one is complete).
void atomic_write(const std::filesystem::path& path, const std::string& content);

// Pages must share size and type: CV_8UC1, CV_16UC1, CV_32FC1 or CV_8UC3/CV_16UC3 (RGB on disk,
// BGR in memory as OpenCV has it). Written atomically.
void write_tiff(const std::filesystem::path& path, const std::vector<cv::Mat>& pages,
                const std::string& description = {});
inline void write_tiff(const std::filesystem::path& path, const cv::Mat& image,
                       const std::string& description = {}) {
  write_tiff(path, std::vector<cv::Mat>{image}, description);
}

// Every page of a TIFF. Throws ImageIoError naming the file on any problem. A file cut off after
// some complete pages returns those pages when `allow_truncated` is true.
std::vector<cv::Mat> read_tiff(const std::filesystem::path& path, bool allow_truncated = false);

// read_tiff() one page at a time: `page(index, image)` is called for each page as it is decoded,
// and may keep or release the image before the next is read (a stack converted page by page never
// holds more than one page in its stored type). Same errors as read_tiff (allow_truncated = false);
// pages handed over before an error stay handed over.
void read_tiff_pages(const std::filesystem::path& path,
                     const std::function<void(std::size_t, cv::Mat&)>& page);

// A TIFF's size from its directories alone (no pixel is read): the first page's width, height and
// samples per pixel, the number of pages, and the largest page's samples (width x height x
// samples per pixel). For checking what reading a file would cost before reading it. Throws
// ImageIoError when it is not a readable TIFF.
struct TiffShape {
  int width = 0, height = 0, channels = 0;
  std::size_t pages = 0;
  std::uint64_t max_page_samples = 0;
};
TiffShape tiff_shape(const std::filesystem::path& path);

// How many leading pages of a TIFF read back whole (every row of each), one page in memory at a
// time; 0 when the file is not a readable TIFF. For recovering a stack cut off while appending.
std::size_t readable_tiff_pages(const std::filesystem::path& path);

// Makes a TIFF end after its first `pages` pages (pages >= 1) in place: the next-page offset of
// page `pages` - 1 becomes 0, so a directory chain left dangling by a cut-off append (a page whose
// directory never reached the disk) no longer points past what is there. Readers (libtiff,
// tifffile) then see exactly `pages` pages without warnings. Throws ImageIoError.
void seal_tiff(const std::filesystem::path& path, std::size_t pages);

// A single PNG, JPEG or TIFF image (the first page of a TIFF), told apart by its first bytes (a
// .tif/.tiff name is always read as TIFF), unchanged depth: 8 or 16 bit, grey or BGR (an alpha
// channel is dropped). Other formats are refused with an ImageIoError naming the file.
cv::Mat read_image(const std::filesystem::path& path);

// A TIFF in memory, written as write_tiff writes a file (same page types).
std::string encode_tiff(const std::vector<cv::Mat>& pages, const std::string& description = {});
inline std::string encode_tiff(const cv::Mat& image, const std::string& description = {}) {
  return encode_tiff(std::vector<cv::Mat>{image}, description);
}

// PNG in memory (libpng). 8- or 16-bit, 1 (grey), 3 (BGR) or 4 (BGRA) channels; RGB(A) in the file,
// BGR(A) in memory as OpenCV has it. zlib level 0-9; at 1 and below the fast settings (one filter,
// run-length compression), as OpenCV's PNG writer uses by default. Throws std::invalid_argument on
// an unsupported image.
std::string encode_png(const cv::Mat& image, int compression = 1);
// encode_png() written atomically to `path`; throws ImageIoError naming it.
void write_png(const std::filesystem::path& path, const cv::Mat& image, int compression = 1);

// Decodes a PNG as OpenCV's imread(IMREAD_UNCHANGED) did: unchanged depth (8 or 16 bit; 1, 2 and
// 4 bit grey expanded to 8), grey as CV_8UC1/CV_16UC1, colour as BGR, any transparency (alpha,
// grey + alpha, a palette's or colour key's tRNS) as BGRA. Throws ImageIoError naming `name` when
// the bytes are not a PNG, are corrupt or cut short, or declare more than 2^30 pixels.
cv::Mat decode_png(std::string_view bytes, const std::filesystem::path& name);
// Decodes a baseline or progressive 8-bit JPEG: grey as CV_8UC1, colour (and CMYK) as BGR. A file
// cut short decodes with its missing rows grey, as libjpeg (and OpenCV) do; anything libjpeg cannot
// decode throws ImageIoError naming `name`.
cv::Mat decode_jpeg(std::string_view bytes, const std::filesystem::path& name);

// Signatures: PNG, JPEG (FF D8 FF) and TIFF/BigTIFF (II / MM).
bool is_png(std::string_view bytes);
bool is_jpeg(std::string_view bytes);
bool is_tiff(std::string_view bytes);

// Appends pages to a TIFF one at a time (capture streams frames to disk). The file is written
// under `<path>.partial` and renamed to `path` by finish(); every page is flushed as it is
// written, so a killed process leaves a partial file whose complete pages can be read back.
class TiffAppender {
 public:
  explicit TiffAppender(const std::filesystem::path& path, const std::string& description = {});
  ~TiffAppender();
  TiffAppender(const TiffAppender&) = delete;
  TiffAppender& operator=(const TiffAppender&) = delete;

  void append(const cv::Mat& page);
  std::size_t pages() const { return pages_; }
  std::uint64_t bytes_written() const { return bytes_; }
  // fsync, rename to the final path, fsync the folder.
  void finish();
  static std::filesystem::path partial_path(const std::filesystem::path& path);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
  std::filesystem::path path_;
  std::size_t pages_ = 0;
  std::uint64_t bytes_ = 0;
};

// An 8-bit PNG a person can look at. Float images are scaled from [lo, hi] (NaN → black); when
// lo == hi the range is taken from the 1st and 99th percentiles of the finite values.
// colormap: -1 = grey, otherwise an OpenCV cv::ColormapTypes value (e.g. cv::COLORMAP_VIRIDIS).
void write_png_preview(const std::filesystem::path& path, const cv::Mat& image, double lo = 0.0,
                       double hi = 0.0, int colormap = -1);

}  // namespace psfcam::imageio
