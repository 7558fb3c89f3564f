#include "psfcam/pipeline/box_filter.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <opencv2/imgproc.hpp>

namespace psfcam::pipeline {
namespace {

// Bit for bit, row by row (a submatrix's rows are not contiguous).
::testing::AssertionResult identical(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return ::testing::AssertionFailure() << "size or type";
  for (int y = 0; y < a.rows; ++y) {
    const auto* pa = a.ptr<float>(y);
    const auto* pb = b.ptr<float>(y);
    if (std::memcmp(pa, pb, static_cast<std::size_t>(a.cols) * sizeof(float)) != 0) {
      for (int x = 0; x < a.cols; ++x)
        if (std::memcmp(pa + x, pb + x, sizeof(float)) != 0)
          return ::testing::AssertionFailure()
                 << "first difference at (" << x << ", " << y << "): " << pa[x] << " against " << pb[x];
    }
  }
  return ::testing::AssertionSuccess();
}

cv::Mat opencv_box(const cv::Mat& src, int k, bool square) {
  cv::Mat out;
  if (square)
    cv::sqrBoxFilter(src, out, CV_32F, cv::Size(k, k), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  else
    cv::boxFilter(src, out, CV_32F, cv::Size(k, k), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  return out;
}

cv::Mat ours(const cv::Mat& src, int k, bool square) {
  cv::Mat out;
  if (square)
    box_mean_of_squares(src, out, k);
  else
    box_mean(src, out, k);
  return out;
}

// The promise is OpenCV's values exactly, so the oracle is OpenCV itself and the tolerance is 0:
// widths that are and are not multiples of the lanes and of the 128-column tiles, heights that
// are and are not multiples of the four rows summed at once, every window the pipeline uses
// (7 … 33), values of mixed sign and wide range (the running sums' rounding shows there), zeros
// (the sign of a zero sum shows), and submatrices, which read their parent's pixels beyond their
// edges. A wrong carry between tiles, border index or order of additions changes the last bits.
TEST(BoxFilter, EqualsOpenCvsBoxFiltersBitForBit) {
  cv::RNG rng(20261225);
  int cases = 0;
  for (int it = 0; it < 240; ++it) {
    const int width = rng.uniform(1, 400), height = rng.uniform(1, 160), k = 2 * rng.uniform(3, 17) + 1;
    cv::Mat parent(height + 40, width + 40, CV_32F);
    rng.fill(parent, cv::RNG::NORMAL, 0.0, rng.uniform(1e-3, 1e3));
    if (it % 4 == 0) parent.setTo(0.0f, parent > 0.0f);
    const bool view = it % 3 == 0;
    const cv::Mat src = view ? parent(cv::Rect(rng.uniform(0, 41), rng.uniform(0, 41), width, height))
                             : parent(cv::Rect(0, 0, width, height)).clone();
    for (bool square : {false, true}) {
      ASSERT_TRUE(identical(ours(src, k, square), opencv_box(src, k, square)))
          << width << "x" << height << " k " << k << (square ? " squares" : "") << (view ? " view" : "");
      ++cases;
    }
  }
  EXPECT_EQ(cases, 480);
}

// The frame size the sweep runs, with its two windows, and a stripe of it as the index maps read
// one (a row range of the whole frame).
TEST(BoxFilter, EqualsOpenCvOnAFullFrameAndAStripeOfIt) {
  cv::Mat frame(1024, 1280, CV_32F);
  cv::RNG(5).fill(frame, cv::RNG::UNIFORM, -1.0, 1.0);
  for (int k : {11, 17}) {
    for (bool square : {false, true}) {
      EXPECT_TRUE(identical(ours(frame, k, square), opencv_box(frame, k, square))) << "k " << k;
      const cv::Mat stripe = frame.rowRange(235, 533);
      EXPECT_TRUE(identical(ours(stripe, k, square), opencv_box(stripe, k, square))) << "stripe, k " << k;
    }
  }
}

// In place (the output is the input's buffer) gives what a separate output gets.
TEST(BoxFilter, InPlaceEqualsASeparateOutput) {
  cv::Mat image(97, 203, CV_32F);
  cv::RNG(9).fill(image, cv::RNG::UNIFORM, 0.0, 1.0);
  const cv::Mat expected = opencv_box(image, 9, false);
  cv::Mat in_place = image.clone();
  const float* buffer = in_place.ptr<float>();
  box_mean(in_place, in_place, 9);
  EXPECT_TRUE(identical(in_place, expected));
  EXPECT_EQ(in_place.ptr<float>(), buffer) << "the caller's buffer holds the result";
}

// A NaN spreads as it does in OpenCV's running sums: the same pixels come out NaN.
TEST(BoxFilter, NanSpreadsToTheSamePixelsAsInOpenCv) {
  cv::Mat image(60, 150, CV_32F);
  cv::RNG(3).fill(image, cv::RNG::UNIFORM, 0.0, 1.0);
  image.at<float>(30, 70) = std::numeric_limits<float>::quiet_NaN();
  const cv::Mat a = ours(image, 11, false), b = opencv_box(image, 11, false);
  const cv::Mat nan_a = a != a, nan_b = b != b;
  EXPECT_GT(cv::countNonZero(nan_b), 0);
  EXPECT_EQ(cv::countNonZero(nan_a != nan_b), 0);
}

// Several terms in one pass, as the stages use them: each equals OpenCV's box filter of the image
// the term names (cv::multiply's product, cv::absdiff's difference, a view's squares, the sum of
// cv::abs of two planes), and every
// pixel is handed out once.
TEST(BoxFilter, FusedTermsEqualOpenCvsFiltersOfTheirImages) {
  cv::RNG rng(11);
  for (int it = 0; it < 40; ++it) {
    const int width = rng.uniform(1, 300), height = rng.uniform(1, 120), k = 2 * rng.uniform(1, 12) + 1;
    cv::Mat parent(height + 30, width, CV_32F), other(height, width, CV_32F);
    rng.fill(parent, cv::RNG::NORMAL, 0.0, 1.0);
    rng.fill(other, cv::RNG::NORMAL, 0.0, 3.0);
    const cv::Mat view = parent.rowRange(15, 15 + height);  // a stripe of a larger image
    cv::Mat product, difference;
    cv::multiply(view, other, product);
    cv::absdiff(view, other, difference);
    const cv::Mat expected[4] = {opencv_box(product, k, false), opencv_box(difference, k, false),
                                 opencv_box(view, k, true), opencv_box(other, k, false)};
    cv::Mat got[4];
    for (cv::Mat& g : got) g.create(height, width, CV_32F);
    cv::Mat seen = cv::Mat::zeros(height, width, CV_32S);
    box_means({{BoxTerm::Kind::product, &view, &other},
               {BoxTerm::Kind::abs_difference, &view, &other},
               {BoxTerm::Kind::square, &view},
               {BoxTerm::Kind::value, &other}},
              k, [&](int y, int x0, int x1, const float* const* means) {
                for (int t = 0; t < 4; ++t)
                  std::memcpy(got[t].ptr<float>(y) + x0, means[t],
                              static_cast<std::size_t>(x1 - x0) * sizeof(float));
                for (int x = x0; x < x1; ++x) ++seen.at<int>(y, x);
              });
    for (int t = 0; t < 4; ++t)
      ASSERT_TRUE(identical(got[t], expected[t]))
          << "term " << t << ", " << width << "x" << height << " k " << k;
    double lo = 0, hi = 0;
    cv::minMaxLoc(seen, &lo, &hi);
    EXPECT_EQ(lo, 1.0);
    EXPECT_EQ(hi, 1.0);
    // |a| + |b| (the coded pair's residual), a view of a larger image with another
    cv::Mat magnitudes, got_sum(height, width, CV_32F);
    cv::add(cv::Mat(cv::abs(view)), cv::Mat(cv::abs(other)), magnitudes);
    box_means({{BoxTerm::Kind::abs_sum, &view, &other}}, k,
              [&](int y, int x0, int x1, const float* const* means) {
                std::memcpy(got_sum.ptr<float>(y) + x0, means[0],
                            static_cast<std::size_t>(x1 - x0) * sizeof(float));
              });
    ASSERT_TRUE(identical(got_sum, opencv_box(magnitudes, k, false))) << width << "x" << height << " k " << k;
  }
}

// A box filter run from inside another's emit (on the same thread) does not disturb it: each
// gets its own buffers.
TEST(BoxFilter, ANestedCallLeavesTheOuterOneIntact) {
  cv::Mat outer_in(70, 300, CV_32F), inner_in(50, 260, CV_32F);
  cv::RNG(21).fill(outer_in, cv::RNG::UNIFORM, -1.0, 1.0);
  cv::RNG(22).fill(inner_in, cv::RNG::UNIFORM, 0.0, 5.0);
  cv::Mat outer(outer_in.size(), CV_32F), inner;
  int nested = 0;
  box_means({{BoxTerm::Kind::value, &outer_in}}, 11, [&](int y, int x0, int x1, const float* const* means) {
    if (y % 17 == 0) {
      box_mean_of_squares(inner_in, inner, 9);
      ++nested;
    }
    std::memcpy(outer.ptr<float>(y) + x0, means[0], static_cast<std::size_t>(x1 - x0) * sizeof(float));
  });
  EXPECT_GT(nested, 0);
  EXPECT_TRUE(identical(outer, opencv_box(outer_in, 11, false)));
  EXPECT_TRUE(identical(inner, opencv_box(inner_in, 9, true)));
}

// Windows below 7 and other types are OpenCV's own call.
TEST(BoxFilter, SmallWindowsAndOtherTypesAreOpenCvsOwn) {
  cv::Mat image(40, 50, CV_32F);
  cv::RNG(4).fill(image, cv::RNG::UNIFORM, 0.0, 1.0);
  for (int k : {1, 3, 5}) EXPECT_TRUE(identical(ours(image, k, false), opencv_box(image, k, false)));
  cv::Mat bytes;
  image.convertTo(bytes, CV_8U, 255.0);
  cv::Mat out;
  box_mean(bytes, out, 9);
  EXPECT_EQ(out.type(), CV_32F);
  EXPECT_TRUE(identical(out, opencv_box(bytes, 9, false)));
}

}  // namespace
}  // namespace psfcam::pipeline
