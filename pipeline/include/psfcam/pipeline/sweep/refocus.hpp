#pragma once
// Interactive refocus (thesis §6.5.3, last step): a click at (x, y) moves the displayed frame from
// the current one to the frame the index map holds there, through every frame in between.

#include <opencv2/core.hpp>
#include <vector>

namespace psfcam::pipeline::sweep {

struct RefocusPlan {
  int target_frame = 0;
  std::vector<int> frames;  // current_frame, …, target_frame (one step per displayed frame)
};

// `index_map`: CV_32F (NaN = unknown; the nearest known index within 16 px is used). Throws
// PipelineError for a click outside the map, a negative current frame or an empty map.
RefocusPlan refocus_plan(const cv::Mat& index_map, int current_frame, int x, int y);

}  // namespace psfcam::pipeline::sweep
