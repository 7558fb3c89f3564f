#include "psfcam/pipeline/confidence_spread.hpp"

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {

void scale_confidence_by_spread(cv::Mat& confidence, const cv::Mat& value, int ksize, double spread,
                                const std::string& spread_field) {
  if (!(spread > 0.0)) throw PipelineError(spread_field, spread_field + " must be > 0");
  if (ksize < 1 || ksize % 2 == 0) throw PipelineError("ksize", "the spread window must be odd and ≥ 1 px");
  if (confidence.type() != CV_32FC1 || value.type() != CV_32FC1 || confidence.size() != value.size())
    throw PipelineError("confidence", "confidence and value must be CV_32F maps of one size");
  const cv::Mat finite_mask = value == value;
  cv::Mat finite;
  finite_mask.convertTo(finite, CV_32F, 1.0 / 255.0);
  cv::Mat v = value.clone();
  v.setTo(0.0f, ~finite_mask);
  cv::Mat count, sum, sum_sq;
  const cv::Size window(ksize, ksize);
  // The three window sums are independent: side by side on the cores, each over the whole image
  // (the same values as one after the other).
  cv::parallel_for_(
      cv::Range(0, 3),
      [&](const cv::Range& r) {
        for (int i = r.start; i < r.end; ++i) {
          if (i == 0) cv::boxFilter(finite, count, CV_32F, window, {-1, -1}, false, cv::BORDER_REFLECT);
          if (i == 1) cv::boxFilter(v, sum, CV_32F, window, {-1, -1}, false, cv::BORDER_REFLECT);
          if (i == 2) cv::boxFilter(v.mul(v), sum_sq, CV_32F, window, {-1, -1}, false, cv::BORDER_REFLECT);
        }
      },
      3);
  const float inv_spread_sq = static_cast<float>(1.0 / (spread * spread));
  cv::parallel_for_(cv::Range(0, value.rows), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      const float* c = count.ptr<float>(y);
      const float* s1 = sum.ptr<float>(y);
      const float* s2 = sum_sq.ptr<float>(y);
      float* out = confidence.ptr<float>(y);
      for (int x = 0; x < value.cols; ++x) {
        if (c[x] < 0.5f) continue;
        const float mean = s1[x] / c[x];
        const float var = std::max(0.0f, s2[x] / c[x] - mean * mean);
        out[x] *= std::exp(-var * inv_spread_sq);
      }
    }
  });
}

}  // namespace psfcam::pipeline
