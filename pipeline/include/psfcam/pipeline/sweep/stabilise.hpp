#pragma once
// Stage 1: stabilise a focal stack against hand shake and focus breathing (thesis §6.5, fig. 6.6
// step 2). Neighbouring frames are registered to each other (their defocus differs little, so
// features track reliably) by pyramidal Lucas–Kanade on corner features with a forward–backward
// check; each neighbour pair is fitted with every motion model and the stack uses the lowest order
// the data supports by BIC. Tracking works on reduced copies (each frame reduced, stretched and
// given its LK pyramid once); the frame-to-frame transforms are chained to a reference frame and
// every full-size frame is warped onto it once, with Lanczos-4 interpolation (a separable shift for
// the translation model): a shorter kernel's blur depends on each frame's sub-pixel offset and
// biases both the in-focus image and the index (see StabiliseParams::interpolation).

#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "psfcam/pipeline/sweep/stage_report.hpp"

namespace psfcam::pipeline::sweep {

// In order of increasing parameter count (0, 2, 4, 6, 8).
enum class MotionModel { identity, translation, similarity, affine, homography };

const char* to_string(MotionModel model);
std::optional<MotionModel> motion_model_from_string(const std::string& name);
int parameter_count(MotionModel model);

struct StabiliseParams {
  // "auto" (choose the model by BIC), "off" (no registration), or a model name to force it.
  std::string mode = "auto";
  int reference_frame = -1;       // -1 = the middle frame (shortest chains)
  int max_features = 400;         // corners tracked per neighbour pair
  double residual_clip_px = 1.0;  // robust residual: squared errors are clipped at this radius
  int tracking_downscale = 2;     // features are tracked on an image reduced by this factor (1 or 2)
  // Precision of a single track (px). Residuals below it are not evidence for a richer model:
  // the BIC's residual variance is floored at its square. Pyramidal LK on real, noisy, differently
  // defocused neighbours is good to a few hundredths of a pixel, with errors correlated between
  // nearby tracks, which an unfloored BIC would read as structure.
  double tracking_precision_px = 0.05;
  // A neighbour pair whose chosen model explains fewer than this fraction of its tracks within the
  // clip radius is left unregistered (identity): on weak texture LK follows noise, every model
  // then fits equally badly, and chaining such fits invents tens of pixels of motion.
  double min_inlier_fraction = 0.5;
  // Corners are tracked only where one frame of the pair is near its sharpest: a corner is kept
  // when max(S_i, S_i+1) ≥ focus_fraction · max_k S_k at its position (S = local Laplacian
  // energy). Deeply defocused texture next to an occlusion edge moves as the blur changes (the
  // occluder truncates the blur), so its tracks report motion on a static scene; tracks on
  // near-focused texture do not. 0 keeps every corner. A pair left with fewer than
  // `min_gated_tracks` corners keeps its sharpest ones.
  double focus_fraction = 0.5;
  int min_gated_tracks = 8;
  // Interpolation of the warp onto the reference: "lanczos4" (8 taps per axis) or "cubic" (4 taps,
  // a = −0.75). A sub-pixel shift through cubic convolution is a low-pass whose strength depends
  // on the shift's fraction (at half a pixel it passes 0.72 of the amplitude at 0.7 of Nyquist,
  // 1.0 at a whole pixel), so the frames of one stack lose different amounts of fine detail and
  // the focus measure ranks them by their shift as well as by their focus. Lanczos-4 passes 0.97
  // there.
  std::string interpolation = "lanczos4";
  // A neighbour pair the tracks do not explain (fewer than 8, or too few inliers) is registered by
  // dense ECC alignment of the whole pair (a translation) when the correlation it reaches is at
  // least dense_min_response, rather than left unregistered: on weak texture far from focus the
  // corners fail, while a hand's 1.5 px/frame left in breaks the chain for every frame beyond the
  // pair. Aligned neighbours of real texture correlate at 0.99 and more; frames of noise that ECC
  // fits anyway reach 0.1–0.25.
  bool dense_fallback = true;
  double dense_min_response = 0.5;
  // The largest step (px) any neighbour pair's transform may move a corner of the frame: a hand
  // moves a camera at 120 fps by a few pixels between frames at most. A larger step is not camera
  // motion but tracks or ECC following something else: on a simulated stack of weak texture behind
  // moving balls (camera still), LK tracks on the blurred balls gave neighbour shifts growing to
  // 33 px and dense ECC on smooth defocused pairs slid 26–50 px; chained, the far frames drifted
  // 290 px and no pixel's index came out within ±1 frame. A pair beyond the step is left
  // unregistered.
  double max_step_px = 5.0;
};

// A fit of one motion model to one neighbour pair (points of frame i → frame i+1).
struct MotionFit {
  MotionModel model = MotionModel::identity;
  cv::Matx33d transform = cv::Matx33d::eye();
  double clipped_rss_px2 = 0.0;  // Σ min(|residual|², clip²) over all tracked points
  int points = 0;
  int inliers = 0;  // points with |residual| < clip
};

// Fits every motion model to matched points (`from` → `to`, pixels).
std::vector<MotionFit> fit_motion_models(const std::vector<cv::Point2f>& from,
                                         const std::vector<cv::Point2f>& to, double residual_clip_px);

// BIC = n·ln(max(RSS/n, precision²)) + p·ln(n) with n = 2·points, summed over the pairs
// (fits[pair][model]). Returns the model with the lowest total and the totals per model (indexed
// by MotionModel).
MotionModel choose_motion_model(const std::vector<std::vector<MotionFit>>& fits, double tracking_precision_px,
                                std::vector<double>* bic_per_model = nullptr);

// Matched points between two neighbouring frames (CV_32F 0..1 grey), in full-resolution pixels.
void track_neighbour_points(const cv::Mat& from, const cv::Mat& to, const StabiliseParams& params,
                            std::vector<cv::Point2f>& from_points, std::vector<cv::Point2f>& to_points);

// `frame` moved by (dx, dy) px (out(x, y) = frame(x − dx, y − dy)) with cubic convolution and
// replicated borders; the translation model's warp under interpolation = "cubic".
void shift_bicubic(const cv::Mat& frame, double dx, double dy, cv::Mat& out);
// The same with Lanczos-4 (8 taps per axis, weights normalised to 1); the default.
void shift_lanczos4(const cv::Mat& frame, double dx, double dy, cv::Mat& out);

struct StabiliseResult {
  std::vector<cv::Mat> frames;            // warped onto the reference frame
  std::vector<cv::Matx33d> to_reference;  // frame i → reference
  MotionModel model = MotionModel::identity;
  int reference_frame = 0;
  // Where no frame was moved (identity) and tracking reduced the frames (tracking_downscale 2):
  // each returned frame through cv::pyrDown, which the index maps take as their first coarser
  // level instead of reducing the frames again. Empty otherwise.
  std::vector<cv::Mat> reduced;
  StageReport report;
};

// What the stabiliser takes from one frame before any other frame is known: its reduction for
// tracking, that reduction's range (the stack's common 8-bit stretch is their union) and, with the
// focus gate, its local sharpness. A live capture prepares each frame as it arrives
// (StreamingAllInFocus::prepare_tracking), so that after the last frame only the stretch, the
// pyramids, the corners and the pairs' tracking remain.
struct TrackingPrep {
  cv::Mat reduced;            // the frame through cv::pyrDown (tracking_downscale 2), else empty
  double lo = 0.0, hi = 0.0;  // the reduced frame's range
  cv::Mat sharpness;          // local Laplacian energy per cell; empty without the focus gate
  // Buffers for the stage's 8-bit image and LK pyramid of the frame (allocate_tracking_buffers),
  // written in place there: a pyramid made after the last frame then faults in no fresh pages.
  cv::Mat grey8;
  std::vector<cv::Mat> pyramid;
  // What it was made for; stabilise_stack uses a prep only where these are the run's.
  int down = 0;
  bool gate = false;
  cv::Size frame_size;
};

// The buffers a prep for frames of `frame_size` holds (its reduction, 8-bit image and pyramid),
// allocated and written once (the pages faulted in), for a live capture to set up before its
// frames come.
void allocate_tracking_buffers(cv::Size frame_size, const StabiliseParams& params, TrackingPrep& into);
// The corner detector run once per core on a blank reduced frame: its work buffers then wait in the
// pipelines' buffer pool (keep_freed_buffers) for the stage, whose first detection on each thread
// would otherwise fault them in (about 20 ms a thread on the development VM, where a page fault
// costs about 10 µs).
void warm_up_corner_detector(cv::Size frame_size, const StabiliseParams& params);

// `frame`: CV_32F grey. `into`: a prep whose buffers are reused (the reduction written in place
// when it has the size), or a fresh one.
void prepare_tracking_frame(const cv::Mat& frame, const StabiliseParams& params, TrackingPrep& into);

// `frames`: CV_32F grey, same size. Frames are moved in and warped in place. `prepared`: empty, or
// one prep per frame (prepare_tracking_frame on that frame, as it is given here); any made with
// other parameters or for another frame size is prepared again. The result does not depend on
// which were given.
StabiliseResult stabilise_stack(std::vector<cv::Mat> frames, const StabiliseParams& params,
                                std::vector<TrackingPrep> prepared = {});

}  // namespace psfcam::pipeline::sweep
