#include "psfcam/imageio/imageio.hpp"

#include <gtest/gtest.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <csignal>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

using namespace psfcam::imageio;
namespace fs = std::filesystem;

namespace {
fs::path tmp(const std::string& name) {
  return fs::temp_directory_path() / ("psfcam-io-" + std::to_string(::getpid()) + "-" + name);
}
}  // namespace

TEST(ImageIo, MultiPage16BitAndFloatRoundTrip) {
  cv::Mat a(31, 17, CV_16UC1), b(31, 17, CV_16UC1);
  cv::randu(a, 0, 4096);
  cv::randu(b, 0, 65535);
  write_tiff(tmp("s.tif"), std::vector<cv::Mat>{a, b}, "desc");
  auto pages = read_tiff(tmp("s.tif"));
  ASSERT_EQ(pages.size(), 2u);
  EXPECT_EQ(cv::norm(pages[0], a, cv::NORM_INF), 0);
  EXPECT_EQ(cv::norm(pages[1], b, cv::NORM_INF), 0);
  cv::Mat f(9, 11, CV_32FC1, cv::Scalar(0.25f));
  f.at<float>(3, 4) = std::numeric_limits<float>::quiet_NaN();
  write_tiff(tmp("f.tif"), f);
  auto g = read_tiff(tmp("f.tif"))[0];
  EXPECT_EQ(g.type(), CV_32FC1);
  EXPECT_TRUE(std::isnan(g.at<float>(3, 4)));
  EXPECT_FLOAT_EQ(g.at<float>(0, 0), 0.25f);
  fs::remove(tmp("s.tif"));
  fs::remove(tmp("f.tif"));
}

TEST(ImageIo, ColourIsStoredAsRgbAndReadBackAsBgr) {
  cv::Mat c(4, 5, CV_8UC3, cv::Scalar(10, 20, 30));
  write_tiff(tmp("c.tif"), c);
  EXPECT_EQ(cv::norm(read_tiff(tmp("c.tif"))[0], c, cv::NORM_INF), 0);
  // OpenCV (an independent reader) agrees on the channel order.
  cv::Mat via_cv = cv::imread(tmp("c.tif").string(), cv::IMREAD_UNCHANGED);
  EXPECT_EQ(cv::norm(via_cv, c, cv::NORM_INF), 0);
  fs::remove(tmp("c.tif"));
}

TEST(ImageIo, MissingAndCorruptFilesAreNamedErrors) {
  EXPECT_THROW(read_tiff("/nonexistent.tif"), ImageIoError);
  std::ofstream(tmp("bad.tif")) << "II*\0garbage";
  try {
    read_tiff(tmp("bad.tif"));
    FAIL();
  } catch (const ImageIoError& e) {
    EXPECT_EQ(e.path(), tmp("bad.tif"));
  }
  fs::remove(tmp("bad.tif"));
}

TEST(ImageIo, AppenderLeavesReadablePagesWhenNotFinished) {
  const fs::path p = tmp("a.tif");
  // The writing process dies with the appender open: no destructor, no exit handler runs.
  const pid_t pid = ::fork();
  if (pid == 0) {
    TiffAppender app(p);
    for (int i = 0; i < 3; ++i) app.append(cv::Mat(6, 7, CV_16UC1, cv::Scalar(i + 1)));
    ::_exit(0);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  ASSERT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0);
  EXPECT_FALSE(fs::exists(p));
  auto pages = read_tiff(TiffAppender::partial_path(p), true);
  ASSERT_GE(pages.size(), 2u);  // at least every page before the last is complete on disk
  EXPECT_EQ(pages[1].at<std::uint16_t>(0, 0), 2);
  fs::remove(TiffAppender::partial_path(p));
}

TEST(ImageIo, AtomicWriteReplacesWholeFile) {
  const fs::path p = tmp("x.json");
  atomic_write(p, "first");
  atomic_write(p, "second");
  std::ifstream in(p);
  std::string s;
  in >> s;
  EXPECT_EQ(s, "second");
  fs::remove(p);
  EXPECT_THROW(atomic_write("/nonexistent-dir/x", "y"), ImageIoError);
}

TEST(ImageIo, PreviewHandlesNaN) {
  cv::Mat f(10, 10, CV_32FC1, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
  f(cv::Rect(0, 0, 5, 10)).setTo(1.0f);
  write_png_preview(tmp("p.png"), f, 0, 0, cv::COLORMAP_VIRIDIS);
  cv::Mat png = cv::imread(tmp("p.png").string());
  ASSERT_FALSE(png.empty());
  EXPECT_EQ(png.at<cv::Vec3b>(0, 9), cv::Vec3b(0, 0, 0));
  fs::remove(tmp("p.png"));
}

// /dev/full answers every write with ENOSPC: the file cannot even be started.
TEST(ImageIo, AppenderOnAFullDiskFailsAtCreationNamingTheFile) {
  if (!fs::exists("/dev/full")) GTEST_SKIP() << "no /dev/full";
  const fs::path path = tmp("full.tif");
  fs::remove(TiffAppender::partial_path(path));
  fs::create_symlink("/dev/full", TiffAppender::partial_path(path));
  try {
    TiffAppender app(path, "full disk");
    FAIL() << "an appender was created on a full disk";
  } catch (const ImageIoError& e) {
    EXPECT_EQ(e.path(), path);
    EXPECT_NE(std::string(e.what()).find("cannot create"), std::string::npos) << e.what();
  }
  EXPECT_FALSE(fs::exists(path));
  fs::remove(TiffAppender::partial_path(path));
}

// The disk fills up part-way through a stack: a file-size limit makes every write past 400 KiB
// fail (EFBIG) as a full disk would (ENOSPC). Pages before it stay readable, the torn page is not
// counted, no page follows it, and the file is never renamed to its final name.
TEST(ImageIo, AppenderThatRunsOutOfSpaceKeepsItsCompletePagesAndRefusesToFinalise) {
  const fs::path path = tmp("fills.tif");
  fs::remove(path);
  fs::remove(TiffAppender::partial_path(path));
  const cv::Mat page(256, 320, CV_16UC1, cv::Scalar(1234));  // 160 KiB
  rlimit old{};
  ASSERT_EQ(::getrlimit(RLIMIT_FSIZE, &old), 0);
  auto* old_handler = std::signal(SIGXFSZ, SIG_IGN);
  std::size_t pages = 0;
  std::string error;
  {
    TiffAppender app(path, "fills up");
    rlimit lim = old;
    lim.rlim_cur = 400 * 1024;
    ASSERT_EQ(::setrlimit(RLIMIT_FSIZE, &lim), 0);
    try {
      for (int i = 0; i < 10; ++i) app.append(page);
    } catch (const ImageIoError& e) {
      error = e.what();
      EXPECT_EQ(e.path(), path);
    }
    pages = app.pages();
    EXPECT_THROW(app.append(page), ImageIoError);
    ::setrlimit(RLIMIT_FSIZE, &old);
    EXPECT_THROW(app.finish(), ImageIoError);
  }
  std::signal(SIGXFSZ, old_handler);
  EXPECT_NE(error.find("disk full"), std::string::npos) << error;
  EXPECT_EQ(pages, 2u);  // 2 × 160 KiB fit under 400 KiB, the third does not
  EXPECT_FALSE(fs::exists(path));
  const auto back = read_tiff(TiffAppender::partial_path(path), /*allow_truncated=*/true);
  ASSERT_GE(back.size(), pages);
  EXPECT_EQ(back[1].at<std::uint16_t>(100, 100), 1234);
  fs::remove(TiffAppender::partial_path(path));
}
