#include "psfcam/pipeline/stack_io.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <opencv2/imgcodecs.hpp>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {
namespace {
namespace fs = std::filesystem;

class StackIo : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ =
        fs::temp_directory_path() /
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
  void expect_errors_name_the_file(FocalStack (*load)(const fs::path&, int));
  fs::path dir_;
};

// load_stack_unit_grey converts each page as it is read; its frames must be what load_stack's
// frames give through to_unit_grey, bit for bit, whatever tells the bit depth.
void expect_same_as_load_then_convert(const fs::path& p) {
  const FocalStack stored = load_stack(p), grey = load_stack_unit_grey(p);
  ASSERT_EQ(grey.size(), stored.size()) << p;
  EXPECT_EQ(grey.bit_depth, stored.bit_depth) << p;
  EXPECT_EQ(grey.colour, stored.colour) << p;
  EXPECT_EQ(grey.meta, stored.meta) << p;
  ASSERT_EQ(grey.focus_distance_m.size(), stored.focus_distance_m.size()) << p;
  for (int i = 0; i < stored.size(); ++i) {
    const cv::Mat want = to_unit_grey(stored.frames[static_cast<std::size_t>(i)], stored.bit_depth);
    const cv::Mat& got = grey.frames[static_cast<std::size_t>(i)];
    ASSERT_EQ(got.type(), CV_32FC1) << p;
    EXPECT_EQ(cv::norm(got, want, cv::NORM_INF), 0.0) << p << " frame " << i;
  }
}

cv::Mat ramp(cv::Size size, int type, double top) {
  cv::Mat f(size, CV_64FC(CV_MAT_CN(type)));
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width * f.channels(); ++x)
      f.ptr<double>(y)[x] = top * ((x * 7 + y * 13) % 101) / 100.0;
  cv::Mat out;
  f.convertTo(out, type);
  return out;
}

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

TEST_F(StackIo, UnitGreyLoadIsLoadThenConvert) {
  const cv::Size size(301, 250);  // 64 KB strips: several per page, the last one shorter
  // A session with a bit depth: each page scaled as it is read.
  fs::create_directories(dir_ / "session");
  imageio::write_tiff(
      dir_ / "session" / "frames.tif",
      std::vector<cv::Mat>{ramp(size, CV_16U, 4000), ramp(size, CV_16U, 3000), ramp(size, CV_16U, 100)});
  write_text(dir_ / "session" / "meta.json",
             R"({"bit_depth": 12, "frames": [{}, {"focus_distance_m": 1}, {}]})");
  expect_same_as_load_then_convert(dir_ / "session");
  // No metadata: 16-bit pages scaled once the largest value (10-bit here) is known.
  imageio::write_tiff(dir_ / "raw16.tif",
                      std::vector<cv::Mat>{ramp(size, CV_16U, 1000), ramp(size, CV_16U, 700)});
  expect_same_as_load_then_convert(dir_ / "raw16.tif");
  // 8-bit grey and colour pages.
  fs::create_directories(dir_ / "eight");
  imageio::write_tiff(dir_ / "eight" / "frames.tif",
                      std::vector<cv::Mat>{ramp(size, CV_8U, 255), ramp(size, CV_8U, 90)});
  expect_same_as_load_then_convert(dir_ / "eight");
  fs::create_directories(dir_ / "colour");
  imageio::write_tiff(dir_ / "colour" / "frames.tif",
                      std::vector<cv::Mat>{ramp(size, CV_16UC3, 60000), ramp(size, CV_16UC3, 5000)});
  expect_same_as_load_then_convert(dir_ / "colour");
  EXPECT_TRUE(load_stack_unit_grey(dir_ / "colour").colour);
  // A folder of single images goes through load_stack.
  fs::create_directories(dir_ / "pngs");
  cv::imwrite((dir_ / "pngs" / "a.png").string(), ramp(size, CV_8UC3, 200));
  cv::imwrite((dir_ / "pngs" / "b.png").string(), ramp(size, CV_8UC3, 100));
  expect_same_as_load_then_convert(dir_ / "pngs");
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
  for (auto* load : {&load_stack, &load_stack_unit_grey}) expect_errors_name_the_file(load);
}

void StackIo::expect_errors_name_the_file(FocalStack (*load)(const fs::path&, int)) {
  auto expect_error = [load](const fs::path& p, const std::string& needle) {
    try {
      load(p, 2);
      ADD_FAILURE() << "no error for " << p;
    } catch (const PipelineError& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expect_error(dir_ / "missing.tif", "missing.tif");
  expect_error(dir_ / std::string(300, 'n'), "too long");  // a name the system refuses to look up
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
  write_text(bad_meta / "meta.json",
             R"({"frames": [{"focus_distance_m": 1}, {"focus_distance_m": -2}, {}]})");
  expect_error(bad_meta, "frames[1].focus_distance_m");
}

}  // namespace
}  // namespace psfcam::pipeline
