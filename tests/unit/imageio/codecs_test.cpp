// imageio's PNG and JPEG codecs against OpenCV's imgcodecs (the oracle: what the readers gave when
// they went through OpenCV), and hostile input: every corruption is an ImageIoError naming the file.
#include <gtest/gtest.h>
#include <unistd.h>

#include <array>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "psfcam/imageio/confined.hpp"
#include "psfcam/imageio/imageio.hpp"

using namespace psfcam::imageio;
namespace fs = std::filesystem;

namespace {

fs::path tmp(const std::string& name) {
  return fs::temp_directory_path() / ("psfcam-codecs-" + std::to_string(::getpid()) + "-" + name);
}

std::string cv_encode(const std::string& ext, const cv::Mat& img, const std::vector<int>& params = {}) {
  std::vector<uchar> buf;
  EXPECT_TRUE(cv::imencode(ext, img, buf, params));
  return std::string(buf.begin(), buf.end());
}

cv::Mat cv_decode(const std::string& bytes) {
  return cv::imdecode(std::vector<uchar>(bytes.begin(), bytes.end()), cv::IMREAD_UNCHANGED);
}

bool same(const cv::Mat& a, const cv::Mat& b) {
  return a.type() == b.type() && a.size() == b.size() && (a.empty() || cv::norm(a, b, cv::NORM_INF) == 0);
}

cv::Mat random_image(int type, cv::Size size = {37, 23}, unsigned seed = 1) {
  cv::Mat m(size, type);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0, CV_MAT_DEPTH(type) == CV_16U ? 65536 : 256);
  return m;
}

// A PNG written chunk by chunk (for the layouts OpenCV's writer never makes: palette, grey + alpha,
// 1/2/4-bit grey, tRNS). The image data goes into stored (uncompressed) deflate blocks.
std::uint32_t crc32(const std::string& s) {
  std::uint32_t c = 0xffffffffu;
  for (unsigned char ch : s) {
    c ^= ch;
    for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xedb88320u & (0u - (c & 1u)));
  }
  return ~c;
}
std::string be32(std::uint32_t v) {
  return {static_cast<char>(v >> 24), static_cast<char>(v >> 16), static_cast<char>(v >> 8),
          static_cast<char>(v)};
}
std::string chunk(const std::string& type, const std::string& data) {
  return be32(static_cast<std::uint32_t>(data.size())) + type + data + be32(crc32(type + data));
}
std::string zlib_stored(const std::string& raw) {
  std::string z("\x78\x01", 2);
  std::size_t pos = 0;
  do {
    const std::size_t n = std::min<std::size_t>(65535, raw.size() - pos);
    const bool last = pos + n == raw.size();
    z += static_cast<char>(last ? 1 : 0);
    z += static_cast<char>(n & 0xff);
    z += static_cast<char>(n >> 8);
    z += static_cast<char>(~n & 0xff);
    z += static_cast<char>((~n >> 8) & 0xff);
    z += raw.substr(pos, n);
    pos += n;
  } while (pos < raw.size());
  std::uint32_t a = 1, b = 0;
  for (unsigned char ch : raw) {
    a = (a + ch) % 65521;
    b = (b + a) % 65521;
  }
  return z + be32((b << 16) | a);
}
// `rows`: each row's packed bytes (without the filter byte).
std::string make_png(int w, int h, int bit_depth, int colour_type, const std::vector<std::string>& rows,
                     const std::string& plte = {}, const std::string& trns = {}) {
  std::string ihdr = be32(static_cast<std::uint32_t>(w)) + be32(static_cast<std::uint32_t>(h));
  ihdr += static_cast<char>(bit_depth);
  ihdr += static_cast<char>(colour_type);
  ihdr += std::string(3, '\0');
  std::string raw;
  for (const auto& r : rows) raw += '\0' + r;
  std::string png("\x89PNG\r\n\x1a\n", 8);
  png += chunk("IHDR", ihdr);
  if (!plte.empty()) png += chunk("PLTE", plte);
  if (!trns.empty()) png += chunk("tRNS", trns);
  return png + chunk("IDAT", zlib_stored(raw)) + chunk("IEND", "");
}

}  // namespace

TEST(Codecs, PngRoundTripsAndAgreesWithOpenCv) {
  for (int type : {CV_8UC1, CV_16UC1, CV_8UC3, CV_16UC3, CV_8UC4, CV_16UC4}) {
    const cv::Mat img = random_image(type);
    for (int level : {0, 1, 6, 9}) {
      const std::string ours = encode_png(img, level);
      EXPECT_TRUE(same(decode_png(ours, "ours.png"), img)) << cv::typeToString(type) << " level " << level;
      EXPECT_TRUE(same(cv_decode(ours), img)) << "OpenCV reads ours: " << cv::typeToString(type);
    }
    EXPECT_TRUE(same(decode_png(cv_encode(".png", img), "cv.png"), img))
        << "ours reads OpenCV's: " << cv::typeToString(type);
  }
  EXPECT_THROW(encode_png(cv::Mat(3, 3, CV_32F), 1), std::invalid_argument);
  EXPECT_THROW(encode_png(cv::Mat(), 1), std::invalid_argument);
}

// Layouts OpenCV's writer does not make, decoded as OpenCV's imdecode(IMREAD_UNCHANGED) does.
TEST(Codecs, PngLayoutsDecodeAsOpenCvDecodesThem) {
  const std::string plte("\x10\x20\x30\xff\x00\x80\x00\xff\x00", 9);
  const std::vector<std::pair<const char*, std::string>> cases{
      {"1-bit grey", make_png(10, 2, 1, 0, {std::string("\xa5\xc0", 2), std::string("\x0f\x40", 2)})},
      {"2-bit grey", make_png(5, 2, 2, 0, {std::string("\x1b\xc0", 2), std::string("\xe4\x40", 2)})},
      {"4-bit grey", make_png(3, 2, 4, 0, {std::string("\x0f\x70", 2), std::string("\xf0\x30", 2)})},
      {"grey + tRNS", make_png(3, 1, 8, 0, {std::string("\x01\x02\x03", 3)}, {}, std::string("\x00\x02", 2))},
      {"grey + alpha",
       make_png(2, 2, 8, 4, {std::string("\x10\xff\x20\x00", 4), std::string("\x30\x80\x40\x40", 4)})},
      {"16-bit grey + alpha", make_png(1, 1, 16, 4, {std::string("\x12\x34\xff\xff", 4)})},
      {"palette",
       make_png(3, 2, 8, 3, {std::string("\x00\x01\x02", 3), std::string("\x02\x01\x00", 3)}, plte)},
      {"4-bit palette", make_png(3, 1, 4, 3, {std::string("\x01\x20", 2)}, plte)},
      {"palette + tRNS",
       make_png(3, 1, 8, 3, {std::string("\x00\x01\x02", 3)}, plte, std::string("\x80\xff", 2))},
      {"RGB + colour key", make_png(2, 1, 8, 2, {std::string("\x01\x02\x03\x04\x05\x06", 6)}, {},
                                    std::string("\x00\x01\x00\x02\x00\x03", 6))},
  };
  for (const auto& [what, png] : cases) {
    const cv::Mat theirs = cv_decode(png);
    ASSERT_FALSE(theirs.empty()) << what;
    const cv::Mat ours = decode_png(png, "case.png");
    EXPECT_TRUE(same(ours, theirs)) << what << ": ours " << cv::typeToString(ours.type()) << " " << ours
                                    << "\nOpenCV " << cv::typeToString(theirs.type()) << " " << theirs;
  }
}

TEST(Codecs, JpegDecodesAsOpenCvDecodes) {
  cv::Mat colour = random_image(CV_8UC3, {67, 45}, 2), grey = random_image(CV_8UC1, {67, 45}, 3);
  cv::GaussianBlur(colour, colour, cv::Size(), 2.0);
  cv::GaussianBlur(grey, grey, cv::Size(), 2.0);
  for (int quality : {50, 92}) {
    for (bool progressive : {false, true}) {
      const std::vector<int> params{cv::IMWRITE_JPEG_QUALITY, quality, cv::IMWRITE_JPEG_PROGRESSIVE,
                                    progressive};
      for (const cv::Mat* img : {&colour, &grey}) {
        const std::string jpg = cv_encode(".jpg", *img, params);
        const cv::Mat ours = decode_jpeg(jpg, "x.jpg");
        EXPECT_TRUE(same(ours, cv_decode(jpg)))
            << "quality " << quality << " progressive " << progressive << " channels " << img->channels();
        // A sanity bound on the decoded image itself (quality 50 with 4:2:0 chroma reaches 4.7 grey
        // levels of mean error on this colour noise).
        EXPECT_LT(cv::norm(ours, *img, cv::NORM_L1) / static_cast<double>(img->total() * img->channels()),
                  8.0);
      }
    }
  }
}

TEST(Codecs, ReadImageTellsFormatsByTheirBytes) {
  const cv::Mat c16 = random_image(CV_16UC3), g8 = random_image(CV_8UC1);
  const cv::Mat bgra = random_image(CV_8UC4);
  std::ofstream(tmp("a.png"), std::ios::binary) << encode_png(c16);
  std::ofstream(tmp("png-named.jpg"), std::ios::binary) << encode_png(g8);
  std::ofstream(tmp("alpha.png"), std::ios::binary) << encode_png(bgra);
  std::ofstream(tmp("b.jpeg"), std::ios::binary) << cv_encode(".jpg", g8);
  write_tiff(tmp("c.tif"), c16);
  fs::copy_file(tmp("c.tif"), tmp("tiff-without-extension"), fs::copy_options::overwrite_existing);
  EXPECT_TRUE(same(read_image(tmp("a.png")), c16));
  EXPECT_TRUE(same(read_image(tmp("png-named.jpg")), g8));
  cv::Mat bgr;
  cv::cvtColor(bgra, bgr, cv::COLOR_BGRA2BGR);
  EXPECT_TRUE(same(read_image(tmp("alpha.png")), bgr)) << "alpha is dropped";
  EXPECT_EQ(read_image(tmp("b.jpeg")).type(), CV_8UC1);
  EXPECT_TRUE(same(read_image(tmp("c.tif")), c16));
  EXPECT_TRUE(same(read_image(tmp("tiff-without-extension")), c16));
  // A format imageio does not read (BMP) is refused, naming the file.
  std::ofstream(tmp("d.bmp"), std::ios::binary) << cv_encode(".bmp", g8);
  try {
    read_image(tmp("d.bmp"));
    FAIL();
  } catch (const ImageIoError& e) {
    EXPECT_EQ(e.path(), tmp("d.bmp"));
    EXPECT_NE(std::string(e.what()).find("not a PNG, JPEG or TIFF"), std::string::npos) << e.what();
  }
  EXPECT_THROW(read_image(tmp("missing.png")), ImageIoError);
  for (const char* n :
       {"a.png", "png-named.jpg", "alpha.png", "b.jpeg", "c.tif", "tiff-without-extension", "d.bmp"})
    fs::remove(tmp(n));
}

TEST(Codecs, WritePngIsAtomicAndNamesTheFileOnError) {
  const cv::Mat img = random_image(CV_16UC1);
  write_png(tmp("w.png"), img);
  EXPECT_TRUE(same(cv::imread(tmp("w.png").string(), cv::IMREAD_UNCHANGED), img));
  fs::remove(tmp("w.png"));
  try {
    write_png("/nonexistent-dir/w.png", img);
    FAIL();
  } catch (const ImageIoError& e) {
    EXPECT_EQ(e.path(), fs::path("/nonexistent-dir/w.png"));
  }
  EXPECT_THROW(write_png(tmp("f.png"), cv::Mat(2, 2, CV_32F)), ImageIoError);
}

TEST(Codecs, TiffInMemoryIsWhatWriteTiffWrites) {
  for (const cv::Mat& img : {random_image(CV_16UC1), random_image(CV_8UC3), random_image(CV_8UC1)}) {
    const std::string bytes = encode_tiff(img, "desc");
    EXPECT_TRUE(same(cv_decode(bytes), img)) << cv::typeToString(img.type());
    std::ofstream(tmp("m.tif"), std::ios::binary) << bytes;
    EXPECT_TRUE(same(read_tiff(tmp("m.tif")).at(0), img));
  }
  const std::string two =
      encode_tiff(std::vector<cv::Mat>{random_image(CV_16UC1), random_image(CV_16UC1, {37, 23}, 5)});
  std::ofstream(tmp("m.tif"), std::ios::binary) << two;
  EXPECT_EQ(read_tiff(tmp("m.tif")).size(), 2u);
  fs::remove(tmp("m.tif"));
}

// Every truncation and many single-byte corruptions of a valid PNG and JPEG either decode or throw
// ImageIoError naming the file (no crash, no other exception: the unit suite runs under ASan too).
TEST(Codecs, CorruptFilesAreNamedErrors) {
  cv::Mat img = random_image(CV_8UC3, {24, 16}, 4);
  cv::GaussianBlur(img, img, cv::Size(), 1.5);
  const std::string png = encode_png(img, 6), jpg = cv_encode(".jpg", img);
  const auto check = [](const std::string& bytes, bool jpeg, const std::string& what) {
    try {
      const cv::Mat m = jpeg ? decode_jpeg(bytes, "hostile.img") : decode_png(bytes, "hostile.img");
      EXPECT_FALSE(m.empty()) << what;
    } catch (const ImageIoError& e) {
      EXPECT_EQ(std::string(e.what()).rfind("hostile.img: ", 0), 0u) << what << ": " << e.what();
    } catch (const std::exception& e) {
      ADD_FAILURE() << what << ": not an ImageIoError: " << e.what();
    }
  };
  for (const auto& [bytes, jpeg] : {std::pair{png, false}, std::pair{jpg, true}}) {
    for (std::size_t n = 0; n < bytes.size(); n += std::max<std::size_t>(1, bytes.size() / 300))
      check(bytes.substr(0, n), jpeg, "cut at " + std::to_string(n));
    cv::RNG rng(7);
    for (int i = 0; i < 400; ++i) {
      std::string b = bytes;
      const auto at = static_cast<std::size_t>(rng.uniform(0, static_cast<int>(b.size())));
      b[at] = static_cast<char>(rng.uniform(0, 256));
      check(b, jpeg, "byte " + std::to_string(at));
    }
  }
  // A cut IDAT and a wrong CRC are errors (not partial images).
  EXPECT_THROW(decode_png(png.substr(0, png.size() / 2), "cut.png"), ImageIoError);
  std::string bad_crc = png;
  bad_crc[29] ^= 1;  // the IHDR chunk's CRC
  EXPECT_THROW(decode_png(bad_crc, "crc.png"), ImageIoError);
  EXPECT_THROW(decode_png("", "empty.png"), ImageIoError);
  EXPECT_THROW(decode_jpeg("\xff\xd8\xff", "short.jpg"), ImageIoError);
  EXPECT_THROW(decode_jpeg("GIF89a", "gif.jpg"), ImageIoError);
}

// A header may declare anything; nothing that large is allocated.
TEST(Codecs, HugeDeclaredSizesAreRefusedBeforeDecoding) {
  EXPECT_THROW(decode_png(make_png(1 << 21, 4, 8, 0, {}), "wide.png"), ImageIoError);  // libpng's own limit
  try {
    decode_png(make_png(40000, 40000, 8, 0, {}), "big.png");
    FAIL();
  } catch (const ImageIoError& e) {
    EXPECT_NE(std::string(e.what()).find("declares 40000 x 40000"), std::string::npos) << e.what();
  }
}
