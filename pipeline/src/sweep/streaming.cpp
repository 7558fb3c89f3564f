#include "psfcam/pipeline/sweep/streaming.hpp"

#include "psfcam/pipeline/session_runner.hpp"

#include <cmath>

namespace psfcam::pipeline::sweep {

StreamingAllInFocus::StreamingAllInFocus(cv::Size size, int frame_count, int bit_depth,
                                         AllInFocusParams params)
    : size_(size), frame_count_(frame_count), bit_depth_(bit_depth), params_(params) {
  if (size.width < 1 || size.height < 1)
    throw PipelineError("size", "streaming all-in-focus: frame size must be positive");
  if (frame_count < 1)
    throw PipelineError("frame_count", "streaming all-in-focus: frame count must be ≥ 1, got " +
                                           std::to_string(frame_count));
  if (bit_depth < 1 || bit_depth > 16)
    throw PipelineError("bit_depth", "bit depth must be 1..16, got " + std::to_string(bit_depth));
  if (params.d < 3 || params.d % 2 == 0)
    throw PipelineError("params.d", "d must be an odd patch size ≥ 3, got " + std::to_string(params.d));
  frames_.reserve(static_cast<std::size_t>(frame_count));
  for (int i = 0; i < frame_count; ++i) frames_.emplace_back(size, CV_32F, cv::Scalar(0));
  seen_.assign(static_cast<std::size_t>(frame_count), false);
  sharpness_.assign(static_cast<std::size_t>(frame_count), 0.0);
  weight_.create(size, CV_32F);
  laplacian_.create(size, CV_32F);
  scratch_.create(size, CV_32F);
  accumulator_ = AllInFocusAccumulator(size, params.eps, params.power);
}

void StreamingAllInFocus::push(const cv::Mat& frame16, int index) {
  if (index < 0 || index >= frame_count_)
    throw PipelineError("index", "frame index " + std::to_string(index) + " outside 0.." +
                                     std::to_string(frame_count_ - 1));
  if (seen_[static_cast<std::size_t>(index)])
    throw PipelineError("index", "frame " + std::to_string(index) + " was already pushed");
  if (frame16.size() != size_ || frame16.channels() != 1 ||
      (frame16.depth() != CV_16U && frame16.depth() != CV_8U))
    throw PipelineError("frame", "frame " + std::to_string(index) + " must be a " +
                                     std::to_string(size_.width) + "x" + std::to_string(size_.height) +
                                     " 8 or 16-bit grey image, got " + std::to_string(frame16.cols) + "x" +
                                     std::to_string(frame16.rows) + " " + cv::typeToString(frame16.type()));
  cv::Mat& f = frames_[static_cast<std::size_t>(index)];
  const int bits = frame16.depth() == CV_8U ? 8 : bit_depth_;
  frame16.convertTo(f, CV_32F, 1.0 / (std::ldexp(1.0, bits) - 1.0));
  focus_weight(f, params_.d, weight_, laplacian_, scratch_, params_.prefilter);
  sharpness_[static_cast<std::size_t>(index)] = cv::mean(weight_)[0];
  accumulator_.add(f, weight_);
  seen_[static_cast<std::size_t>(index)] = true;
  ++pushed_;
}

std::size_t StreamingAllInFocus::bytes_allocated() const {
  const std::size_t plane = static_cast<std::size_t>(size_.area()) * sizeof(float);
  return plane * (frames_.size() + 3) + accumulator_.bytes();
}

}  // namespace psfcam::pipeline::sweep
