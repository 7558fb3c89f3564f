// PNG (libpng) and JPEG (libjpeg) in memory. Both libraries report errors through a callback that
// must not return; it longjmps back to the setjmp in the function that called the library. Those
// functions hold only trivially destructible locals (a longjmp skips destructors), and the image
// they fill is allocated by their caller, so a corrupt file leaves nothing behind but the message.

#include <algorithm>
#include <csetjmp>
#include <cstdint>
#include <cstdio>  // before jpeglib.h, which uses FILE and size_t without including them
#include <cstring>
#include <opencv2/imgproc.hpp>
#include <vector>

// A block of its own, so that include sorting keeps libjpeg below <cstdio>.
#include <jpeglib.h>
#include <png.h>
#include <zlib.h>

#include "psfcam/imageio/imageio.hpp"

namespace psfcam::imageio {
namespace fs = std::filesystem;

namespace {

// The largest image decoded at all (a header may declare anything): each side at most 2^20 and at
// most 2^30 pixels. A caller with a tighter budget checks the header first (decode_png_checked).
constexpr std::uint64_t kMaxSide = std::uint64_t{1} << 20;
constexpr std::uint64_t kMaxPixels = std::uint64_t{1} << 30;

void check_declared_size(const fs::path& name, const char* format, std::uint64_t w, std::uint64_t h) {
  if (w == 0 || h == 0 || w > kMaxSide || h > kMaxSide || w * h > kMaxPixels)
    throw ImageIoError(name, std::string("the ") + format + " header declares " + std::to_string(w) + " x " +
                                 std::to_string(h) + " pixels (imageio decodes at most 2^30 pixels, " +
                                 "2^20 a side)");
}

// ---------------------------------------------------------------------------------------------
// PNG decoding

struct PngReader {
  png_structp png = nullptr;
  png_infop info = nullptr;
  const unsigned char* data = nullptr;
  std::size_t size = 0, pos = 0;
  char error[256] = "";
  ~PngReader() {
    if (png) png_destroy_read_struct(&png, info ? &info : nullptr, nullptr);
  }
};

void png_fail(png_structp png, png_const_charp msg) {
  auto* r = static_cast<PngReader*>(png_get_error_ptr(png));
  std::snprintf(r->error, sizeof r->error, "%s", msg ? msg : "libpng error");
  png_longjmp(png, 1);
}

void png_quiet(png_structp, png_const_charp) {}

void png_read_memory(png_structp png, png_bytep out, png_size_t n) {
  auto* r = static_cast<PngReader*>(png_get_io_ptr(png));
  if (r->size - r->pos < n) png_error(png, "the file ends before the image does");
  std::memcpy(out, r->data + r->pos, n);
  r->pos += n;
}

struct PngLayout {
  std::uint32_t width = 0, height = 0;
  int channels = 0, depth = 0;  // after the transforms below: 1, 3 or 4 channels of 8 or 16 bits
};

// The header, and the transforms that give what OpenCV's imread(IMREAD_UNCHANGED) gives: grey stays
// grey (1, 2 and 4 bit expanded to 8, a transparent colour dropped), colour becomes BGR, and any
// alpha (an alpha channel, a palette's or a colour key's transparency) BGRA, grey + alpha included.
// 16-bit samples in host order.
bool png_begin(PngReader& r, PngLayout& out) {
  if (setjmp(png_jmpbuf(r.png))) return false;
  png_set_read_fn(r.png, &r, png_read_memory);
  png_read_info(r.png, r.info);
  png_uint_32 w = 0, h = 0;
  int bit_depth = 0, color_type = 0;
  png_get_IHDR(r.png, r.info, &w, &h, &bit_depth, &color_type, nullptr, nullptr, nullptr);
  const bool has_trns = png_get_valid(r.png, r.info, PNG_INFO_tRNS) != 0;
  const bool colour = (color_type & PNG_COLOR_MASK_COLOR) != 0 || color_type == PNG_COLOR_TYPE_GRAY_ALPHA;
  const bool alpha = (color_type & PNG_COLOR_MASK_ALPHA) != 0 || (colour && has_trns);
  if (bit_depth == 16) png_set_swap(r.png);
  if (alpha)
    png_set_tRNS_to_alpha(r.png);
  else
    png_set_strip_alpha(r.png);
  if (color_type == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(r.png);
  if (!colour && bit_depth < 8) png_set_expand_gray_1_2_4_to_8(r.png);
  if ((color_type & PNG_COLOR_MASK_COLOR) != 0)
    png_set_bgr(r.png);
  else if (colour)
    png_set_gray_to_rgb(r.png);
  png_set_interlace_handling(r.png);
  png_read_update_info(r.png, r.info);
  out.width = w;
  out.height = h;
  out.channels = png_get_channels(r.png, r.info);
  out.depth = png_get_bit_depth(r.png, r.info);
  return true;
}

bool png_rows(PngReader& r, png_bytep* rows) {
  if (setjmp(png_jmpbuf(r.png))) return false;
  png_read_image(r.png, rows);
  png_read_end(r.png, nullptr);
  return true;
}

// ---------------------------------------------------------------------------------------------
// PNG encoding

struct PngWriter {
  png_structp png = nullptr;
  png_infop info = nullptr;
  std::string out;
  char error[256] = "";
  ~PngWriter() {
    if (png) png_destroy_write_struct(&png, info ? &info : nullptr);
  }
};

void png_write_fail(png_structp png, png_const_charp msg) {
  auto* w = static_cast<PngWriter*>(png_get_error_ptr(png));
  std::snprintf(w->error, sizeof w->error, "%s", msg ? msg : "libpng error");
  png_longjmp(png, 1);
}

void png_write_memory(png_structp png, png_bytep data, png_size_t n) {
  auto* w = static_cast<PngWriter*>(png_get_io_ptr(png));
  try {
    w->out.append(reinterpret_cast<const char*>(data), n);
  } catch (...) {
    png_error(png, "out of memory");
  }
}

void png_flush_nothing(png_structp) {}

bool png_write_all(PngWriter& w, const cv::Mat& img, int compression, png_bytep* rows) {
  if (setjmp(png_jmpbuf(w.png))) return false;
  png_set_write_fn(w.png, &w, png_write_memory, png_flush_nothing);
  const int channels = img.channels();
  const int color_type = channels == 1   ? PNG_COLOR_TYPE_GRAY
                         : channels == 3 ? PNG_COLOR_TYPE_RGB
                                         : PNG_COLOR_TYPE_RGB_ALPHA;
  png_set_IHDR(w.png, w.info, static_cast<png_uint_32>(img.cols), static_cast<png_uint_32>(img.rows),
               img.depth() == CV_16U ? 16 : 8, color_type, PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT,
               PNG_FILTER_TYPE_DEFAULT);
  // The fast settings (one filter, run-length zlib) at level 1; the default filter choice otherwise.
  if (compression <= 1) {
    png_set_filter(w.png, PNG_FILTER_TYPE_BASE, PNG_FILTER_SUB);
    png_set_compression_strategy(w.png, Z_RLE);
  }
  png_set_compression_level(w.png, compression);
  png_write_info(w.png, w.info);
  if (channels >= 3) png_set_bgr(w.png);
  if (img.depth() == CV_16U) png_set_swap(w.png);
  png_write_image(w.png, rows);
  png_write_end(w.png, nullptr);
  return true;
}

// ---------------------------------------------------------------------------------------------
// JPEG decoding

struct JpegError {
  jpeg_error_mgr mgr;  // first: libjpeg's pointer to it is a pointer to this
  std::jmp_buf jump;
  char message[JMSG_LENGTH_MAX];
};

void jpeg_fail(j_common_ptr c) {
  auto* e = reinterpret_cast<JpegError*>(c->err);
  (*c->err->format_message)(c, e->message);
  std::longjmp(e->jump, 1);
}

// Warnings (a file cut short is one: libjpeg fills the missing rows with grey) are not errors, as
// with OpenCV's reader.
void jpeg_quiet(j_common_ptr, int) {}

struct JpegReader {
  jpeg_decompress_struct cinfo{};
  JpegError err{};
  bool created = false;
  ~JpegReader() {
    if (created) jpeg_destroy_decompress(&cinfo);
  }
};

bool jpeg_header(JpegReader& r, const unsigned char* data, std::size_t size) {
  r.cinfo.err = jpeg_std_error(&r.err.mgr);
  r.err.mgr.error_exit = jpeg_fail;
  r.err.mgr.emit_message = jpeg_quiet;
  if (setjmp(r.err.jump)) return false;
  jpeg_create_decompress(&r.cinfo);
  r.created = true;
  jpeg_mem_src(&r.cinfo, data, static_cast<unsigned long>(size));
  jpeg_read_header(&r.cinfo, TRUE);
  return true;
}

// Grey stays grey; colour is decoded to BGR; CMYK and YCCK to CMYK (converted by the caller).
bool jpeg_begin(JpegReader& r) {
  if (setjmp(r.err.jump)) return false;
  switch (r.cinfo.jpeg_color_space) {
    case JCS_GRAYSCALE:
      r.cinfo.out_color_space = JCS_GRAYSCALE;
      break;
    case JCS_CMYK:
    case JCS_YCCK:
      r.cinfo.out_color_space = JCS_CMYK;
      break;
    default:
      r.cinfo.out_color_space = JCS_EXT_BGR;
      break;
  }
  jpeg_start_decompress(&r.cinfo);
  return true;
}

bool jpeg_rows(JpegReader& r, unsigned char* const* rows) {
  if (setjmp(r.err.jump)) return false;
  while (r.cinfo.output_scanline < r.cinfo.output_height) {
    JSAMPROW row = rows[r.cinfo.output_scanline];
    if (jpeg_read_scanlines(&r.cinfo, &row, 1) != 1) {  // suspended: not expected from memory
      std::snprintf(r.err.message, sizeof r.err.message, "the decoder stopped at row %u",
                    static_cast<unsigned>(r.cinfo.output_scanline));
      return false;
    }
  }
  jpeg_finish_decompress(&r.cinfo);
  return true;
}

std::string trimmed(const char* msg) {
  std::string s(msg);
  while (!s.empty() && (s.back() == '\n' || s.back() == '.')) s.pop_back();
  return s;
}

}  // namespace

cv::Mat decode_png(std::string_view bytes, const fs::path& name) {
  if (!is_png(bytes)) throw ImageIoError(name, "not a PNG image");
  PngReader r;
  r.data = reinterpret_cast<const unsigned char*>(bytes.data());
  r.size = bytes.size();
  r.png = png_create_read_struct(PNG_LIBPNG_VER_STRING, &r, png_fail, png_quiet);
  if (r.png) r.info = png_create_info_struct(r.png);
  if (!r.png || !r.info) throw ImageIoError(name, "cannot start the PNG decoder (out of memory)");
  PngLayout layout;
  if (!png_begin(r, layout)) throw ImageIoError(name, std::string("not a readable PNG: ") + r.error);
  check_declared_size(name, "PNG", layout.width, layout.height);
  if ((layout.depth != 8 && layout.depth != 16) ||
      (layout.channels != 1 && layout.channels != 3 && layout.channels != 4))
    throw ImageIoError(name, "unsupported PNG layout: " + std::to_string(layout.channels) + " channels of " +
                                 std::to_string(layout.depth) + " bits");
  cv::Mat img(static_cast<int>(layout.height), static_cast<int>(layout.width),
              CV_MAKETYPE(layout.depth == 16 ? CV_16U : CV_8U, layout.channels));
  std::vector<png_bytep> rows(static_cast<std::size_t>(img.rows));
  for (int y = 0; y < img.rows; ++y) rows[static_cast<std::size_t>(y)] = img.ptr(y);
  if (!png_rows(r, rows.data())) throw ImageIoError(name, std::string("not a readable PNG: ") + r.error);
  return img;
}

std::string encode_png(const cv::Mat& image, int compression) {
  const int depth = image.depth(), channels = image.channels();
  if (image.empty() || (depth != CV_8U && depth != CV_16U) ||
      (channels != 1 && channels != 3 && channels != 4))
    throw std::invalid_argument(
        "encode_png: expected a non-empty 8- or 16-bit image with 1, 3 or 4 channels, got " +
        cv::typeToString(image.type()));
  PngWriter w;
  w.png = png_create_write_struct(PNG_LIBPNG_VER_STRING, &w, png_write_fail, png_quiet);
  if (w.png) w.info = png_create_info_struct(w.png);
  if (!w.png || !w.info) throw std::runtime_error("encode_png: cannot start the PNG encoder (out of memory)");
  std::vector<png_bytep> rows(static_cast<std::size_t>(image.rows));
  for (int y = 0; y < image.rows; ++y) rows[static_cast<std::size_t>(y)] = const_cast<uchar*>(image.ptr(y));
  w.out.reserve(image.total() * image.elemSize() / 4 + 1024);
  if (!png_write_all(w, image, std::clamp(compression, 0, 9), rows.data()))
    throw std::runtime_error(std::string("encode_png: ") + w.error);
  return std::move(w.out);
}

void write_png(const fs::path& path, const cv::Mat& image, int compression) {
  std::string bytes;
  try {
    bytes = encode_png(image, compression);
  } catch (const std::exception& e) {
    throw ImageIoError(path, std::string("PNG encoding failed: ") + e.what());
  }
  atomic_write(path, bytes);
}

cv::Mat decode_jpeg(std::string_view bytes, const fs::path& name) {
  if (!is_jpeg(bytes)) throw ImageIoError(name, "not a JPEG image");
  JpegReader r;
  if (!jpeg_header(r, reinterpret_cast<const unsigned char*>(bytes.data()), bytes.size()))
    throw ImageIoError(name, "not a readable JPEG: " + trimmed(r.err.message));
  check_declared_size(name, "JPEG", r.cinfo.image_width, r.cinfo.image_height);
  if (!jpeg_begin(r)) throw ImageIoError(name, "not a readable JPEG: " + trimmed(r.err.message));
  const int w = static_cast<int>(r.cinfo.output_width), h = static_cast<int>(r.cinfo.output_height);
  const int comps = r.cinfo.output_components;
  if (comps != 1 && comps != 3 && comps != 4)
    throw ImageIoError(name, "unsupported JPEG layout: " + std::to_string(comps) + " components");
  cv::Mat img(h, w, CV_8UC(comps));
  std::vector<unsigned char*> rows(static_cast<std::size_t>(h));
  for (int y = 0; y < h; ++y) rows[static_cast<std::size_t>(y)] = img.ptr(y);
  if (!jpeg_rows(r, rows.data())) throw ImageIoError(name, "not a readable JPEG: " + trimmed(r.err.message));
  if (comps != 4) return img;
  // CMYK as Adobe writes it (inverted: 255 is no ink), so each colour is its value times K.
  const bool inverted = r.cinfo.saw_Adobe_marker != 0;
  cv::Mat bgr(h, w, CV_8UC3);
  for (int y = 0; y < h; ++y) {
    const unsigned char* s = img.ptr(y);
    unsigned char* d = bgr.ptr(y);
    for (int x = 0; x < w; ++x, s += 4, d += 3) {
      int c = s[0], m = s[1], ye = s[2], k = s[3];
      if (!inverted) {
        c = 255 - c;
        m = 255 - m;
        ye = 255 - ye;
        k = 255 - k;
      }
      d[0] = static_cast<unsigned char>((ye * k + 127) / 255);
      d[1] = static_cast<unsigned char>((m * k + 127) / 255);
      d[2] = static_cast<unsigned char>((c * k + 127) / 255);
    }
  }
  return bgr;
}

bool is_png(std::string_view bytes) {
  static const unsigned char kSig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  return bytes.size() >= 8 && std::memcmp(bytes.data(), kSig, 8) == 0;
}

bool is_jpeg(std::string_view bytes) {
  return bytes.size() >= 3 && static_cast<unsigned char>(bytes[0]) == 0xff &&
         static_cast<unsigned char>(bytes[1]) == 0xd8 && static_cast<unsigned char>(bytes[2]) == 0xff;
}

bool is_tiff(std::string_view bytes) {
  return bytes.size() >= 4 && (bytes.compare(0, 4, std::string_view("II*\0", 4)) == 0 ||
                               bytes.compare(0, 4, std::string_view("MM\0*", 4)) == 0 ||
                               bytes.compare(0, 4, std::string_view("II+\0", 4)) == 0 ||
                               bytes.compare(0, 4, std::string_view("MM\0+", 4)) == 0);
}

}  // namespace psfcam::imageio
