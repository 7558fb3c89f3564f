#include <fcntl.h>
#include <gtest/gtest.h>
#include <tiffio.h>
#include <unistd.h>

#include <cstdarg>
#include <filesystem>

#include "psfcam/imageio/imageio.hpp"

using namespace psfcam::imageio;
namespace fs = std::filesystem;

namespace {

fs::path tmp(const std::string& name) {
  return fs::temp_directory_path() / ("psfcam-seal-" + std::to_string(::getpid()) + "-" + name);
}

int g_messages = 0;
void count_message(const char*, const char*, va_list) { ++g_messages; }

// Pages libtiff reads and how many errors and warnings it reports on the way.
std::pair<int, int> libtiff_read(const fs::path& p) {
  const TIFFErrorHandler old_error = TIFFSetErrorHandler(count_message);
  const TIFFErrorHandler old_warning = TIFFSetWarningHandler(count_message);
  g_messages = 0;
  int pages = 0;
  if (TIFF* tif = TIFFOpen(p.c_str(), "r")) {
    do ++pages;
    while (TIFFReadDirectory(tif));
    TIFFClose(tif);
  }
  TIFFSetErrorHandler(old_error);
  TIFFSetWarningHandler(old_warning);
  return {pages, g_messages};
}

// Points the next-page offset of (classic, little-endian) page `page` past the end of the file,
// as a page whose directory never reached the disk leaves it.
void dangle(const fs::path& p, int page) {
  TIFF* tif = TIFFOpen(p.c_str(), "r");
  ASSERT_NE(tif, nullptr);
  ASSERT_EQ(TIFFSetDirectory(tif, static_cast<tdir_t>(page)), 1);
  const std::uint64_t ifd = TIFFCurrentDirOffset(tif);
  ASSERT_FALSE(TIFFIsBigTIFF(tif));
  TIFFClose(tif);
  const int fd = ::open(p.c_str(), O_RDWR);
  unsigned char c[2];
  ASSERT_EQ(::pread(fd, c, 2, static_cast<off_t>(ifd)), 2);
  const std::uint64_t entries = c[0] | (c[1] << 8);
  const std::uint32_t bogus = static_cast<std::uint32_t>(fs::file_size(p) + 4096);
  unsigned char b[4] = {static_cast<unsigned char>(bogus), static_cast<unsigned char>(bogus >> 8),
                        static_cast<unsigned char>(bogus >> 16), static_cast<unsigned char>(bogus >> 24)};
  ASSERT_EQ(::pwrite(fd, b, 4, static_cast<off_t>(ifd + 2 + 12 * entries)), 4);
  ::close(fd);
}

}  // namespace

TEST(TiffSeal, ADanglingNextPageOffsetIsRewrittenToZero) {
  const fs::path p = tmp("dangling.tif");
  std::vector<cv::Mat> pages;
  for (int i = 0; i < 3; ++i) pages.emplace_back(6, 7, CV_16UC1, cv::Scalar(i + 1));
  write_tiff(p, pages);
  dangle(p, 2);
  // libtiff finds three pages but complains about the fourth the chain points to.
  const auto before = libtiff_read(p);
  EXPECT_EQ(before.first, 3);
  EXPECT_GT(before.second, 0);
  EXPECT_EQ(readable_tiff_pages(p), 3u);
  seal_tiff(p, 3);
  EXPECT_EQ(libtiff_read(p), std::make_pair(3, 0));
  const auto back = read_tiff(p);
  ASSERT_EQ(back.size(), 3u);
  EXPECT_EQ(back[2].at<std::uint16_t>(0, 0), 3);
  fs::remove(p);
}

TEST(TiffSeal, SealingEarlierDropsTheLaterPagesFromTheChain) {
  const fs::path p = tmp("cut.tif");
  TiffAppender app(p);
  for (int i = 0; i < 4; ++i) app.append(cv::Mat(5, 5, CV_16UC1, cv::Scalar(i)));
  app.finish();
  seal_tiff(p, 2);  // BigTIFF: the appender writes one
  EXPECT_EQ(libtiff_read(p), std::make_pair(2, 0));
  EXPECT_EQ(readable_tiff_pages(p), 2u);
  EXPECT_THROW(seal_tiff(p, 5), ImageIoError);
  fs::remove(p);
}
