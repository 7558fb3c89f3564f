#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "psfcam/imageio/imageio.hpp"

using namespace psfcam::imageio;
namespace fs = std::filesystem;

namespace {
fs::path tmp(const std::string& name) { return fs::temp_directory_path() / ("psfcam-io-" + std::to_string(::getpid()) + "-" + name); }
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
  {
    auto* app = new TiffAppender(p);  // never finished nor destroyed: as if the process died
    for (int i = 0; i < 3; ++i) app->append(cv::Mat(6, 7, CV_16UC1, cv::Scalar(i + 1)));
  }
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
