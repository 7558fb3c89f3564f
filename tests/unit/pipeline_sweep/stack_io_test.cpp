#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/stack_io.hpp"

#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>

#include <cmath>
#include <fstream>

namespace psfcam::pipeline {
namespace {
namespace fs = std::filesystem;

class StackIo : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("psfcam_stack_io_" + std::string(::testing::UnitTest::GetInstance()->current_test_info()->name()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  void write_text(const fs::path& p, const std::string& s) { std::ofstream(p) << s; }
  std::vector<cv::Mat> pages(int n, int type = CV_16U, cv::Size size = {16, 12}) {
    std::vector<cv::Mat> v;
    for (int i = 0; i < n; ++i) v.emplace_back(size, type, cv::Scalar::all(100 * (i + 1)));
    return v;
  }
  fs::path dir_;
};

TEST_F(StackIo, SessionFolderReadsFramesAndFocusDistances) {
  imageio::write_tiff(dir_ / "frames.tif", pages(3));
  write_text(dir_ / "meta.json", R"({"rig": {"sensor": {"bit_depth": 12}}, "frames": [
      {"focus_distance_m": 0.4}, {"focus_distance_m": 1.0}, {"focus_distance_m": null, "focus_at_infinity": true}]})");
  const FocalStack s = load_stack(dir_);
  ASSERT_EQ(s.size(), 3);
  EXPECT_EQ(s.bit_depth, 12);
  EXPECT_DOUBLE_EQ(s.focus_distance_m[0], 0.4);
  EXPECT_TRUE(std::isinf(s.focus_distance_m[2]));
  EXPECT_TRUE(s.has_focus_distances());
  const cv::Mat u = to_unit_grey(s.frames[1], s.bit_depth);
  EXPECT_NEAR(u.at<float>(0, 0), 200.0f / 4095.0f, 1e-7f);
}

TEST_F(StackIo, FolderOfImagesIsSortedByNameWithoutMetadata) {
  // Names sort as frame order; colour 8-bit PNGs become grey by luma.
  cv::imwrite((dir_ / "b_001.png").string(), cv::Mat(8, 8, CV_8UC3, cv::Scalar(50, 50, 50)));
  cv::imwrite((dir_ / "b_000.png").string(), cv::Mat(8, 8, CV_8UC3, cv::Scalar(10, 10, 10)));
  cv::imwrite((dir_ / "b_002.png").string(), cv::Mat(8, 8, CV_8UC3, cv::Scalar(90, 90, 90)));
  write_text(dir_ / "notes.txt", "ignored");
  const FocalStack s = load_stack(dir_);
  ASSERT_EQ(s.size(), 3);
  EXPECT_EQ(s.frames[0].at<cv::Vec3b>(0, 0)[0], 10);
  EXPECT_EQ(s.frames[2].at<cv::Vec3b>(0, 0)[0], 90);
  EXPECT_FALSE(s.has_focus_distances());
  EXPECT_TRUE(std::isnan(s.focus_distance_m[1]));
  EXPECT_NEAR(to_unit_grey(s.frames[1], s.bit_depth).at<float>(0, 0), 50.0f / 255.0f, 1e-3f);
}

TEST_F(StackIo, TiffFileUsesMetaJsonBesideIt) {
  imageio::write_tiff(dir_ / "stack.tif", pages(2));
  write_text(dir_ / "meta.json", R"({"frames": [{"focus_distance_m": 2.0}, {"focus_distance_m": 1.5}]})");
  const FocalStack s = load_stack(dir_ / "stack.tif");
  EXPECT_EQ(s.size(), 2);
  EXPECT_DOUBLE_EQ(s.focus_distance_m[1], 1.5);
  EXPECT_EQ(s.bit_depth, 8);  // no bit depth in meta.json: the largest value (200) fits 8 bits
}

TEST_F(StackIo, ErrorsNameTheFile) {
  auto expect_error = [](const fs::path& p, const std::string& needle) {
    try {
      load_stack(p);
      ADD_FAILURE() << "no error for " << p;
    } catch (const PipelineError& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expect_error(dir_ / "missing.tif", "missing.tif");
  write_text(dir_ / "corrupt.tif", "not a tiff at all");
  expect_error(dir_ / "corrupt.tif", "corrupt.tif");
  imageio::write_tiff(dir_ / "one.tif", pages(1));
  expect_error(dir_ / "one.tif", "at least 2");

  const fs::path mixed = dir_ / "mixed";
  fs::create_directories(mixed);
  cv::imwrite((mixed / "a.png").string(), cv::Mat(8, 8, CV_8U, cv::Scalar(1)));
  cv::imwrite((mixed / "b.png").string(), cv::Mat(8, 9, CV_8U, cv::Scalar(1)));
  expect_error(mixed, "b.png");

  const fs::path bad_meta = dir_ / "bad_meta";
  fs::create_directories(bad_meta);
  imageio::write_tiff(bad_meta / "frames.tif", pages(3));
  write_text(bad_meta / "meta.json", R"({"frames": [{"focus_distance_m": 1.0}]})");
  expect_error(bad_meta, "meta.json");
  write_text(bad_meta / "meta.json", "{ not json");
  expect_error(bad_meta, "meta.json");
  write_text(bad_meta / "meta.json", R"({"frames": [{"focus_distance_m": 1}, {"focus_distance_m": -2}, {}]})");
  expect_error(bad_meta, "frames[1].focus_distance_m");
}

}  // namespace
}  // namespace psfcam::pipeline
