// Noise measured from an image (noise.hpp).
#include "psfcam/pipeline/noise.hpp"

#include <cmath>
#include <string>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {

double measured_noise_sigma(const cv::Mat& frame) {
  if (frame.type() != CV_32FC1)
    throw PipelineError("frames",
                        "noise estimate: frames must be grey CV_32F, got " + cv::typeToString(frame.type()));
  if (frame.rows < 3 || frame.cols < 3) return 0.0;
  // Above 256 rows, 16 rows in every 64 (a quarter of the frame, 300 000 px at 1280×1024) give
  // the estimate to well under 1 %; the live path takes it in the time between two frames.
  const bool bands = frame.rows > 256;
  double sum = 0.0;
  long count = 0;
  for (int y = 1; y < frame.rows - 1; ++y) {
    if (bands && (y - 1) % 64 >= 16) continue;
    const float* a = frame.ptr<float>(y - 1);
    const float* b = frame.ptr<float>(y);
    const float* c = frame.ptr<float>(y + 1);
    float row = 0.0f;
    for (int x = 1; x < frame.cols - 1; ++x) {
      // Immerkær's mask [1 −2 1; −2 4 −2; 1 −2 1] = (second difference across) of (second
      // difference down): it cancels locally planar signal.
      const float da = a[x - 1] - 2.0f * a[x] + a[x + 1];
      const float db = b[x - 1] - 2.0f * b[x] + b[x + 1];
      const float dc = c[x - 1] - 2.0f * c[x] + c[x + 1];
      row += std::abs(da - 2.0f * db + dc);
    }
    sum += row;
    count += frame.cols - 2;
  }
  return count > 0 ? std::sqrt(CV_PI / 2.0) * (sum / static_cast<double>(count)) / 6.0 : 0.0;
}

}  // namespace psfcam::pipeline
