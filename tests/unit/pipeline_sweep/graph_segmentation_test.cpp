#include "psfcam/pipeline/sweep/graph_segmentation.hpp"

#include <gtest/gtest.h>

#include <chrono>
#include <cstdio>
#include <map>
#include <opencv2/imgproc.hpp>
#include <opencv2/ximgproc/segmentation.hpp>
#include <utility>

namespace psfcam::pipeline::sweep {
namespace {

// Uniform noise smoothed to a texture of blobs about `blur` px across, scaled to 0..255.
cv::Mat texture(cv::Size size, int type, unsigned seed, double blur) {
  cv::Mat m(size, CV_32FC(CV_MAT_CN(type)));
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0.0, 255.0);
  if (blur > 0) cv::GaussianBlur(m, m, cv::Size(), blur);
  cv::normalize(m.reshape(1), m.reshape(1), 0.0, 255.0, cv::NORM_MINMAX);
  cv::Mat out;
  m.convertTo(out, type);
  return out;
}

// Pink (1/f) noise, like the simulator's textured scenes: octaves of smoothed noise.
cv::Mat pink(cv::Size size, unsigned seed) {
  cv::Mat sum = cv::Mat::zeros(size, CV_32F);
  for (int o = 0; o < 6; ++o) sum += texture(size, CV_32F, seed + static_cast<unsigned>(o), 0.7 * (1 << o));
  cv::normalize(sum, sum, 0.0, 255.0, cv::NORM_MINMAX);
  return sum;
}

cv::Mat theirs(const cv::Mat& img, double sigma, float k, int min_size) {
  cv::Mat labels;
  cv::ximgproc::segmentation::createGraphSegmentation(sigma, k, min_size)->processImage(img, labels);
  return labels;
}

int max_label(const cv::Mat& labels) {
  double mx = 0;
  cv::minMaxLoc(labels, nullptr, &mx);
  return static_cast<int>(mx);
}

// Both number segments in raster order of first appearance, so equal partitions give equal labels.
void expect_identical(const cv::Mat& img, double sigma, float k, int min_size, const char* what) {
  int count = 0;
  const cv::Mat ours = graph_segmentation(img, sigma, k, min_size, &count);
  const cv::Mat ref = theirs(img, sigma, k, min_size);
  ASSERT_EQ(ours.type(), CV_32S);
  ASSERT_EQ(ours.size(), img.size());
  EXPECT_EQ(count, max_label(ref) + 1) << what;
  EXPECT_EQ(cv::countNonZero(ours != ref), 0) << what << ": sigma " << sigma << " k " << k << " min_size "
                                              << min_size << ", " << count << " segments";
}

TEST(GraphSegmentation, IdenticalToXimgprocOnGreyTextures) {
  const cv::Mat tex = texture({256, 256}, CV_32F, 1, 2.0), p = pink({241, 199}, 7);
  for (double sigma : {0.5, 0.8, 1.5})
    for (float k : {20.0f, 50.0f, 300.0f})
      for (int min_size : {1, 12, 100}) {
        expect_identical(tex, sigma, k, min_size, "blob texture");
        expect_identical(p, sigma, k, min_size, "pink noise");
      }
}

// The share of pixel pairs that two labellings class alike (same segment in both, or different
// segments in both; the Rand index over ordered pairs, self-pairs included), from the contingency
// table.
double pair_agreement(const cv::Mat& a, const cv::Mat& b) {
  std::map<std::pair<int, int>, double> joint;
  std::map<int, double> in_a, in_b;
  for (int y = 0; y < a.rows; ++y)
    for (int x = 0; x < a.cols; ++x) {
      const int la = a.at<int>(y, x), lb = b.at<int>(y, x);
      ++joint[{la, lb}];
      ++in_a[la];
      ++in_b[lb];
    }
  double sa = 0, sb = 0, sj = 0;
  for (const auto& [label, n] : in_a) sa += n * n;
  for (const auto& [label, n] : in_b) sb += n * n;
  for (const auto& [labels, n] : joint) sj += n * n;
  const double total = static_cast<double>(a.total());
  return 1.0 - (sa + sb - 2.0 * sj) / (total * total);
}

// 8-bit images with flat areas and repeated patterns give many edges of exactly equal weight.
// Equal weights are met in the order the edges are listed (a stable sort); ximgproc leaves them in
// std::sort's order. Edges of weight 0 merge in any order, and on the flat and quantised images
// the labels are ximgproc's. On the checker, where steps of equal height tie across the image,
// the small-segment pass can join a small segment to another of its equal-weight neighbours: the
// same number of segments, and the partitions agree on ≥ 99.9 % of pixel pairs (measured
// 99.991 % and above: a few small segments joined differently).
TEST(GraphSegmentation, EqualWeightsInListedOrder) {
  cv::Mat steps(120, 160, CV_8U);
  for (int y = 0; y < steps.rows; ++y)
    for (int x = 0; x < steps.cols; ++x)
      steps.at<uchar>(y, x) = static_cast<uchar>(((x / 8 + y / 8) % 4) * 40);
  const cv::Mat quantised = texture({200, 150}, CV_8U, 3, 3.0) / 32 * 32;
  const cv::Mat flat(64, 64, CV_8U, cv::Scalar(90));
  for (double sigma : {0.5, 1.0})
    for (float k : {10.0f, 50.0f})
      for (int min_size : {1, 25}) {
        expect_identical(quantised, sigma, k, min_size, "quantised texture");
        expect_identical(flat, sigma, k, min_size, "flat");
        int count = 0;
        const cv::Mat ours = graph_segmentation(steps, sigma, k, min_size, &count);
        const cv::Mat ref = theirs(steps, sigma, k, min_size);
        EXPECT_EQ(count, max_label(ref) + 1)
            << "checker: sigma " << sigma << " k " << k << " min_size " << min_size;
        const double agree = pair_agreement(ours, ref);
        std::printf("checker sigma %.1f k %.0f min_size %d: %d segments, pairs agreeing %.5f\n", sigma, k,
                    min_size, count, agree);
        EXPECT_GE(agree, 0.999) << "checker: sigma " << sigma << " k " << k << " min_size " << min_size;
      }
}

TEST(GraphSegmentation, IdenticalToXimgprocOnColourAndOddSizes) {
  const cv::Mat colour = texture({180, 130}, CV_8UC3, 11, 2.5);
  expect_identical(colour, 0.8, 100.0f, 30, "colour 8-bit");
  expect_identical(texture({97, 61}, CV_32FC3, 12, 1.0), 0.5, 50.0f, 10, "colour float");
  expect_identical(texture({1, 50}, CV_32F, 13, 0.0), 0.5, 50.0f, 5, "one row");
  expect_identical(texture({50, 1}, CV_32F, 14, 0.0), 0.5, 50.0f, 5, "one column");
  expect_identical(texture({1, 1}, CV_32F, 15, 0.0), 0.5, 50.0f, 5, "one pixel");
}

// The sweep's case (512² at downscale 2: 256², sigma 0.5, k 50, min_size 12): identical, and timed
// against ximgproc (printed; the sweep's oversegment stage is mostly this).
TEST(GraphSegmentation, SweepSizedImageIdenticalAndTimed) {
  const cv::Mat img = pink({256, 256}, 21);
  using clock = std::chrono::steady_clock;
  double best_ours = 1e9, best_theirs = 1e9;
  cv::Mat ours, ref;
  for (int r = 0; r < 5; ++r) {
    auto t0 = clock::now();
    ours = graph_segmentation(img, 0.5, 50.0f, 12);
    auto t1 = clock::now();
    ref = theirs(img, 0.5, 50.0f, 12);
    auto t2 = clock::now();
    best_ours = std::min(best_ours, std::chrono::duration<double, std::milli>(t1 - t0).count());
    best_theirs = std::min(best_theirs, std::chrono::duration<double, std::milli>(t2 - t1).count());
  }
  std::printf("graph segmentation 256x256: %.2f ms (ximgproc %.2f ms), %d segments\n", best_ours, best_theirs,
              max_label(ours) + 1);
  EXPECT_EQ(cv::countNonZero(ours != ref), 0);
}

TEST(GraphSegmentation, RefusesAnEmptyImage) {
  EXPECT_THROW(graph_segmentation(cv::Mat(), 0.5, 50.0f, 10), std::invalid_argument);
}

}  // namespace
}  // namespace psfcam::pipeline::sweep
