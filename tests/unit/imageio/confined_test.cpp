#include "psfcam/imageio/confined.hpp"

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>

#include "psfcam/imageio/imageio.hpp"

using namespace psfcam::imageio;
namespace fs = std::filesystem;

namespace {

struct Tree {
  fs::path root, outside;
  Tree() {
    const fs::path base = fs::temp_directory_path() / ("psfcam-confined-" + std::to_string(::getpid()));
    root = base / "root";
    outside = base / "outside";
    fs::create_directories(root / "sub");
    fs::create_directories(outside);
    std::ofstream(root / "sub" / "ok.json") << "{\"a\": 1}";
    std::ofstream(outside / "secret") << "secret";
    fs::create_symlink(outside, root / "linkdir");
    fs::create_symlink(outside / "secret", root / "sub" / "linkfile");
  }
  ~Tree() { fs::remove_all(root.parent_path()); }
};

std::string error_of(const fs::path& root, const std::string& rel) {
  try {
    read_file_confined(root, rel, 1 << 20);
  } catch (const NotFound& e) {
    return e.what();
  }
  return "";
}

// A PNG signature and an IHDR chunk declaring w x h 8-bit grey pixels, then IEND: no pixel data.
std::string png_header(std::uint32_t w, std::uint32_t h) {
  std::string s = "\x89PNG\r\n\x1a\n";
  auto be = [&](std::uint32_t v) {
    for (int i = 3; i >= 0; --i) s.push_back(static_cast<char>((v >> (8 * i)) & 0xff));
  };
  be(13);
  s += "IHDR";
  be(w);
  be(h);
  s += std::string("\x08\x00\x00\x00\x00", 5);
  be(0);  // CRC (not checked by the header probe)
  be(0);
  s += "IEND";
  be(0);
  return s;
}

}  // namespace

TEST(Confined, ReadsARegularFileBelowTheRoot) {
  Tree t;
  EXPECT_EQ(read_file_confined(t.root, "sub/ok.json", 100), "{\"a\": 1}");
}

TEST(Confined, SymlinkedComponentsAreRefusedLikeMissingFiles) {
  Tree t;
  const std::string missing = error_of(t.root, "sub/nothing.json");
  ASSERT_FALSE(missing.empty());
  // The symlinks lead to an existing file: the error must not tell it from a missing one.
  EXPECT_EQ(error_of(t.root, "linkdir/secret"), missing);
  EXPECT_EQ(error_of(t.root, "sub/linkfile"), missing);
  EXPECT_EQ(error_of(t.root, "../outside/secret"), missing);
  EXPECT_EQ(error_of(t.root, (t.outside / "secret").string()), missing);
  EXPECT_EQ(error_of(t.root, "sub"), missing);  // a folder is not a regular file
}

TEST(Confined, AFifoIsRefusedWithoutWaitingForAWriter) {
  Tree t;
  ASSERT_EQ(::mkfifo((t.root / "sub" / "fifo").c_str(), 0600), 0);
  // Without O_NONBLOCK this open would block forever (no writer): the test would hang.
  EXPECT_THROW(read_file_confined(t.root, "sub/fifo", 100), NotFound);
}

TEST(Confined, TheSizeIsCheckedBeforeReading) {
  Tree t;
  std::ofstream(t.root / "big") << std::string(1000, 'x');
  EXPECT_THROW(read_file_confined(t.root, "big", 999), std::length_error);
  EXPECT_EQ(read_file_confined(t.root, "big", 1000).size(), 1000u);
}

TEST(Confined, PlainRelativeRefusesEscapesAndNul) {
  for (const std::string& bad :
       std::vector<std::string>{"", "/etc/passwd", "..", ".", "a/../b", "./a", std::string("a\0b", 3)})
    EXPECT_FALSE(plain_relative(bad).has_value()) << bad;
  EXPECT_EQ(plain_relative("a/b.json")->string(), "a/b.json");
}

TEST(Confined, PngHeaderIsCheckedBeforeDecoding) {
  EXPECT_EQ(png_size(png_header(16000, 16000)), cv::Size(16000, 16000));
  EXPECT_FALSE(png_size("GIF89a........................").has_value());
  // 60000² would make OpenCV assert inside imdecode; the header check refuses it first.
  for (std::uint32_t n : {16000u, 60000u}) {
    try {
      decode_png_checked(png_header(n, n), "big.png", 1u << 20);
      FAIL() << n;
    } catch (const ImageIoError& e) {
      EXPECT_NE(std::string(e.what()).find("more than the 1048576 allowed"), std::string::npos) << e.what();
    }
  }
  cv::Mat img(5, 7, CV_8UC1, cv::Scalar(200));
  std::vector<uchar> buf;
  cv::imencode(".png", img, buf);
  const cv::Mat back = decode_png_checked(std::string(buf.begin(), buf.end()), "small.png", 35);
  EXPECT_EQ(back.size(), cv::Size(7, 5));
  EXPECT_THROW(decode_png_checked(std::string(buf.begin(), buf.end()), "small.png", 34), ImageIoError);
}
