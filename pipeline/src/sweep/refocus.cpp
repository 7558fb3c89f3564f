#include "psfcam/pipeline/sweep/refocus.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {

RefocusPlan refocus_plan(const cv::Mat& index_map, int current_frame, int x, int y) {
  if (index_map.empty() || index_map.type() != CV_32F)
    throw PipelineError("index_map", "refocus needs a non-empty CV_32F index map");
  if (x < 0 || y < 0 || x >= index_map.cols || y >= index_map.rows)
    throw PipelineError("x", "click (" + std::to_string(x) + ", " + std::to_string(y) + ") is outside the " +
                                 std::to_string(index_map.cols) + "x" + std::to_string(index_map.rows) +
                                 " index map");
  if (current_frame < 0)
    throw PipelineError("current_frame", "current frame must be ≥ 0, got " + std::to_string(current_frame));
  float target = index_map.at<float>(y, x);
  if (std::isnan(target)) {
    // An unknown pixel takes the nearest known index (a click is less precise than a pixel).
    constexpr int kSearchRadiusPx = 16;
    double best_d2 = std::numeric_limits<double>::infinity();
    for (int dy = -kSearchRadiusPx; dy <= kSearchRadiusPx; ++dy) {
      for (int dx = -kSearchRadiusPx; dx <= kSearchRadiusPx; ++dx) {
        const int xx = x + dx, yy = y + dy;
        if (xx < 0 || yy < 0 || xx >= index_map.cols || yy >= index_map.rows) continue;
        const float v = index_map.at<float>(yy, xx);
        const double d2 = dx * dx + dy * dy;
        if (!std::isnan(v) && d2 < best_d2) {
          best_d2 = d2;
          target = v;
        }
      }
    }
    if (std::isnan(target))
      throw PipelineError("index_map", "no known in-focus index within 16 px of (" + std::to_string(x) +
                                           ", " + std::to_string(y) + ")");
  }
  RefocusPlan plan;
  plan.target_frame = std::max(0, static_cast<int>(std::lround(target)));
  const int step = plan.target_frame >= current_frame ? 1 : -1;
  for (int f = current_frame; f != plan.target_frame; f += step) plan.frames.push_back(f);
  plan.frames.push_back(plan.target_frame);
  return plan;
}

}  // namespace psfcam::pipeline::sweep
