#pragma once
// The per-frame half of the sweep pipeline for a live capture: the daemon pushes frames as they
// arrive; each push converts the frame, computes its focus weight (eq 6.14) and adds it to the
// running in-focus image (eq 6.13), so after the last frame only the index maps remain to do.
// Every buffer is allocated at construction for the given frame count. A push works on the cores
// in stripes of rows (StripedFocusWeights), as the batch stage does: frames pushed in index order
// give the batch stage's image exactly.

#include <cstddef>
#include <opencv2/core.hpp>
#include <optional>
#include <vector>

#include "psfcam/pipeline/sweep/all_in_focus.hpp"
#include "psfcam/pipeline/sweep/stabilise.hpp"

namespace psfcam::pipeline::sweep {

// The in-focus parameters of the live path, and of an offline run, which takes the same path so
// that both give the same outputs: the defaults, with the prefilter on (sweep exposures are short
// and noisy). Where the run's own choice differs, the sweep recomputes the image from the frames
// and says why in its report.
AllInFocusParams live_all_in_focus_params();

class StreamingAllInFocus {
 public:
  // `bit_depth`: significant bits of the pushed frames (their values are scaled by 2^bits − 1).
  StreamingAllInFocus(cv::Size size, int frame_count, int bit_depth = 16, AllInFocusParams params = {});

  // `frame16`: CV_16UC1 (CV_8UC1 accepted) of the constructed size; `index` in [0, frame_count),
  // each once. Throws PipelineError otherwise.
  void push(const cv::Mat& frame16, int index);

  // From now on each push also makes the stabiliser's per-frame half (prepare_tracking_frame with
  // `params`: the frame's reduction, range and local sharpness), so that stabilisation after the
  // last frame starts from it. Call before the first push; the reductions' buffers are allocated
  // (and touched) here, not by a push.
  void prepare_tracking(const StabiliseParams& params);
  // The preps, one per frame (empty without prepare_tracking); moved out, so a second call gives
  // none.
  std::vector<TrackingPrep> take_tracking();

  int pushed() const { return pushed_; }
  bool complete() const { return pushed_ == frame_count_; }
  // After the last push: the coarse tier of the weights (AllInFocusParams::coarse_d) over the
  // stored frames, if some pixel needs it; a push stays the fine tier's work only, so it keeps up
  // with the frame rate. Returns whether the coarse tier was computed (once; later calls: false).
  bool finish();
  // The same over `frames`, which must be the pushed frames as they were pushed: those taken with
  // take_frames(true), before any stage changed them. Throws PipelineError for another frame set.
  bool finish(const std::vector<cv::Mat>& frames);
  bool finished() const { return finished_; }
  // The in-focus image so far (usable before the last frame, e.g. for a live preview); the coarse
  // tier takes part once finish() has computed it. σ for the floors comes from the first, middle
  // and last frames as they arrive. `coarse_fraction`: share of pixels on the coarse tier.
  // `evidence`: AllInFocusAccumulator::result's.
  cv::Mat all_in_focus(double* coarse_fraction = nullptr, cv::Mat* evidence = nullptr) const;
  // σ the coarse tier's floor uses (< 0 until one of those frames arrives).
  double noise_sigma() const { return params_.noise_sigma >= 0.0 ? params_.noise_sigma : sigma_; }
  // Frames as CV_32F 0..1, in index order (valid for pushed indices).
  const std::vector<cv::Mat>& frames() const { return frames_; }
  // Moves the frames out for the rest of the pipeline: the caller then owns the only reference, so a
  // stage that replaces a frame frees the old one. Afterwards frames() is empty and push() is
  // refused. Without `keep_sums` the sums and work buffers are freed too (finish() and the image
  // come first) and all_in_focus() is refused. With it they stay, for a pipeline that forms the
  // image only once it knows the frames were not warped (finish(frames), all_in_focus()), until
  // release_sums().
  std::vector<cv::Mat> take_frames(bool keep_sums = false);
  // Frees the sums and work buffers (about 7 planes); all_in_focus() is refused afterwards.
  void release_sums();
  // Mean focus weight per frame: a per-frame sharpness figure (0 for frames not yet pushed).
  const std::vector<double>& frame_sharpness() const { return sharpness_; }
  std::size_t bytes_allocated() const;
  const AllInFocusParams& params() const { return params_; }
  cv::Size size() const { return size_; }
  int frame_count() const { return frame_count_; }

 private:
  cv::Size size_;
  int frame_count_;
  int bit_depth_;
  AllInFocusParams params_;
  std::vector<cv::Mat> frames_;
  std::vector<bool> seen_;
  std::vector<double> sharpness_;
  StripedFocusWeights weights_;
  CoarseWeight coarse_;
  double sigma_ = -1.0;
  bool finished_ = false;
  bool taken_ = false;
  bool sums_released_ = false;
  AllInFocusAccumulator accumulator_;
  int pushed_ = 0;
  std::optional<StabiliseParams> tracking_;
  std::vector<TrackingPrep> preps_;
};

}  // namespace psfcam::pipeline::sweep
