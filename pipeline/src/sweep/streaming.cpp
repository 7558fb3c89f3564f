#include "psfcam/pipeline/sweep/streaming.hpp"

#include <algorithm>
#include <cmath>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {

AllInFocusParams live_all_in_focus_params() {
  AllInFocusParams p;
  p.prefilter = true;
  return p;
}

StreamingAllInFocus::StreamingAllInFocus(cv::Size size, int frame_count, int bit_depth,
                                         AllInFocusParams params)
    : size_(size), frame_count_(frame_count), bit_depth_(bit_depth), params_(params) {
  if (size.width < 1 || size.height < 1)
    throw PipelineError("size", "streaming all-in-focus: frame size must be positive");
  if (frame_count < 1)
    throw PipelineError(
        "frame_count", "streaming all-in-focus: frame count must be ≥ 1, got " + std::to_string(frame_count));
  if (bit_depth < 1 || bit_depth > 16)
    throw PipelineError("bit_depth", "bit depth must be 1..16, got " + std::to_string(bit_depth));
  validate(params);
  frames_.reserve(static_cast<std::size_t>(frame_count));
  for (int i = 0; i < frame_count; ++i) frames_.emplace_back(size, CV_32F, cv::Scalar(0));
  seen_.assign(static_cast<std::size_t>(frame_count), false);
  sharpness_.assign(static_cast<std::size_t>(frame_count), 0.0);
  weights_ = StripedFocusWeights(size, params.d, params.prefilter);
  // One pass of the weights over a blank frame, summed nowhere: every buffer the first push writes
  // (the stripes', the filters' own on each worker thread) is faulted in here, before the stream,
  // not by the first frame, whose push took 80–290 ms that way against an 8.3 ms frame period.
  weights_.add(frames_.front(), [](int, int, const cv::Mat&) {});
  accumulator_ =
      AllInFocusAccumulator(size, params.eps, params.power, params.coarse_d > 0, params.coarse_d > 0);
  if (params.coarse_d > 0) coarse_.allocate(size);
}

void StreamingAllInFocus::push(const cv::Mat& frame16, int index) {
  if (index < 0 || index >= frame_count_)
    throw PipelineError(
        "index", "frame index " + std::to_string(index) + " outside 0.." + std::to_string(frame_count_ - 1));
  if (taken_) throw PipelineError("frame", "the frames were taken (take_frames): no push follows");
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
  sharpness_[static_cast<std::size_t>(index)] = weights_.add(f, accumulator_);
  // σ as the batch stage takes it: the least of the first, middle and last frames' estimates.
  if (params_.coarse_d > 0 && params_.noise_sigma < 0.0 && is_noise_frame(index, frame_count_)) {
    const double s = sweep::noise_sigma(f);
    sigma_ = sigma_ < 0.0 ? s : std::min(sigma_, s);
  }
  if (tracking_) prepare_tracking_frame(f, *tracking_, preps_[static_cast<std::size_t>(index)]);
  seen_[static_cast<std::size_t>(index)] = true;
  ++pushed_;
}

void StreamingAllInFocus::prepare_tracking(const StabiliseParams& params) {
  if (pushed_ > 0) throw PipelineError("frame", "prepare_tracking comes before the first push");
  tracking_ = params;
  preps_.assign(static_cast<std::size_t>(frame_count_), TrackingPrep{});
  // The reductions (written in place by each push) and the stage's 8-bit images and pyramids.
  for (TrackingPrep& p : preps_) allocate_tracking_buffers(size_, params, p);
  warm_up_corner_detector(size_, params);
}

std::vector<TrackingPrep> StreamingAllInFocus::take_tracking() {
  std::vector<TrackingPrep> out = std::move(preps_);
  preps_.clear();
  tracking_.reset();
  return out;
}

std::vector<cv::Mat> StreamingAllInFocus::take_frames(bool keep_sums) {
  std::vector<cv::Mat> out = std::move(frames_);
  frames_.clear();
  taken_ = true;
  if (!keep_sums) release_sums();
  return out;
}

void StreamingAllInFocus::release_sums() {
  weights_ = StripedFocusWeights{};
  coarse_ = CoarseWeight{};
  accumulator_ = AllInFocusAccumulator{};
  sums_released_ = true;
}

bool StreamingAllInFocus::finish() { return finish(frames_); }

bool StreamingAllInFocus::finish(const std::vector<cv::Mat>& frames) {
  if (!complete() || finished_) return false;
  if (sums_released_) throw PipelineError("frame", "the sums were released: no coarse tier follows");
  if (static_cast<int>(frames.size()) != frame_count_ ||
      std::any_of(frames.begin(), frames.end(),
                  [&](const cv::Mat& f) { return f.size() != size_ || f.type() != CV_32FC1; }))
    throw PipelineError("frames", "the coarse tier needs the " + std::to_string(frame_count_) +
                                      " pushed frames, as they were pushed");
  finished_ = true;
  const double threshold = tier_floors(params_, std::max(0.0, noise_sigma())).fine_threshold;
  if (!accumulator_.needs_coarse(threshold)) return false;
  accumulator_.add_coarse_tier(frames, params_.coarse_d, threshold, coarse_);
  return true;
}

cv::Mat StreamingAllInFocus::all_in_focus(double* coarse_fraction, cv::Mat* evidence) const {
  if (sums_released_) throw PipelineError("frame", "the sums were released (take_frames): no image follows");
  return accumulator_.result(tier_floors(params_, std::max(0.0, noise_sigma())), coarse_fraction, evidence);
}

std::size_t StreamingAllInFocus::bytes_allocated() const {
  const std::size_t plane = static_cast<std::size_t>(size_.area()) * sizeof(float);
  std::size_t preps = 0;
  for (const TrackingPrep& p : preps_) {
    preps += p.reduced.total() * p.reduced.elemSize() + p.grey8.total() * p.grey8.elemSize();
    for (const cv::Mat& level : p.pyramid) {
      cv::Size whole;
      cv::Point ofs;
      level.locateROI(whole, ofs);
      preps += static_cast<std::size_t>(whole.area()) * level.elemSize();
    }
  }
  return plane * frames_.size() + weights_.bytes() + coarse_.bytes() + accumulator_.bytes() + preps;
}

}  // namespace psfcam::pipeline::sweep
