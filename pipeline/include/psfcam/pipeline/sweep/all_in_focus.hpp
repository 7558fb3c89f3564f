#pragma once
// Stage 2: the space-time in-focus image (thesis §6.5.1), a focus-weighted mean of the stack that
// needs no index map: I(x) = Σ_i W_i(x)·F_i(x) / (Σ_i W_i(x) + ε)  (eq 6.13), with W_i(x) the
// variance of the Laplacian over the d×d patch around x in frame i (eq 6.14).

#include <functional>
#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/sweep/stage_report.hpp"

namespace psfcam::pipeline::sweep {

// The scale selection's rule, as report.json states it.
inline constexpr const char* kCoarseTierRule =
    "coarse tier (pyramid level 1, coarse_d x coarse_d) where max_i W_i < scale_snr x sigma^2 x the "
    "high-pass's noise gain";

struct AllInFocusParams {
  int d = 7;           // patch side (odd, ≥ 3)
  double eps = 1e-10;  // ε of eq 6.13, in the units of the (powered) weights
  // The weights of eq 6.13 are W_i^power (eq 6.14's W_i for power 1). With many frames and sensor
  // noise, every defocused frame keeps a noise floor of var(∇²) and together they outweigh the one
  // sharp frame; squaring keeps the ordering and lets the sharp frame dominate (docs/methods.md §5).
  int power = 2;
  // The Laplacian of eq 6.14 is taken after the pyramid's binomial smoothing (high_pass in
  // index_map.hpp): the weights then rank frames by texture, not by their sensor noise. It costs
  // resolution of small blur changes, so the sweep pipeline turns it on only for noisy stacks
  // (noise_to_texture).
  bool prefilter = false;
  // Scale selection. Where no frame's weight stands above the sensor noise's own variance in the
  // high-pass band by `scale_snr` (max_i W_i < scale_snr·σ²·g, g = fine_noise_gain), the d×d
  // patch cannot tell the sharp frame from noise: the pixel takes a coarse tier instead, eq
  // 6.13–6.14 with the weights of pyramid level 1 over coarse_d × coarse_d there (2·coarse_d px
  // at full size; coarse_focus_weight). coarse_d = 0 keeps every pixel on the d×d weights.
  int coarse_d = 15;
  double scale_snr = 8.0;
  // σ of the sensor noise in frame units; < 0: estimated from the stack (the smallest
  // noise_sigma of the first, middle and last frames). 0 (a noise-free stack) keeps every pixel on
  // the fine tier.
  double noise_sigma = -1.0;
};

// PipelineError naming the field for a d, coarse_d, scale_snr or power the stage cannot use.
void validate(const AllInFocusParams& params);

// Sensor noise σ of a frame by Immerkær's estimator (the mean |response| to the 3×3 mask
// [1 −2 1; −2 4 −2; 1 −2 1], which cancels locally planar signal), in the frame's units.
double noise_sigma(const cv::Mat& frame);
// A stack's σ: the smallest noise_sigma of its first, middle and last frames (the most defocused
// frame has the least texture to leak into the estimate). A live capture takes the same three.
bool is_noise_frame(int index, int frame_count);
double stack_noise_sigma(const std::vector<cv::Mat>& frames);

// How much of the sharpest frame's Laplacian energy is noise: 20σ²/max_i var(∇²F_i), with σ from
// stack_noise_sigma and 20 the 3×3 Laplacian's noise gain.
double noise_to_texture(const std::vector<cv::Mat>& frames, double* sigma = nullptr);

// W_i of eq 6.14 for one CV_32FC1 frame: var(Laplacian) over d×d, from the box means of L² and L
// (box_means: cv::boxFilter's values, in one pass). `laplacian` is a work buffer (reused between
// calls).
void focus_weight(const cv::Mat& frame, int d, cv::Mat& weight, cv::Mat& laplacian, bool prefilter = false);
cv::Mat focus_weight(const cv::Mat& frame, int d, bool prefilter = false);

// The coarse tier's weight of a frame and its work buffers, all half size (⌈w/2⌉ × ⌈h/2⌉, CV_32F).
struct CoarseWeight {
  cv::Mat weight, half, laplacian;
  void allocate(cv::Size frame_size);  // at once (a live capture's memory is fixed at its start)
  std::size_t bytes() const { return 3 * weight.total() * sizeof(float); }
};
// var(Laplacian) over coarse_d × coarse_d of pyrDown(frame), into `out.weight`.
void coarse_focus_weight(const cv::Mat& frame, int coarse_d, CoarseWeight& out);

// Variance of the fine tier's high-pass (high_pass) applied to unit white noise: 20 for the 3×3
// Laplacian, less after the binomial prefilter.
double fine_noise_gain(bool prefilter);
// The same for the coarse tier's pyrDown and 3×3 Laplacian, per half-size pixel.
double coarse_noise_gain();

// What the tiers compare weights with, in the units of W: the fine tier's threshold
// (scale_snr·σ²·g_fine) and the noise variance alone in each tier's band (σ²·g).
struct TierFloors {
  double fine_threshold = 0.0;  // 0: every pixel on the fine tier
  double fine_noise = 0.0;
  double coarse_noise = 0.0;
};
TierFloors tier_floors(const AllInFocusParams& params, double sigma);

// Running sums of eq 6.13. Where every weight vanishes (a flat or saturated region) the result
// falls back to the plain mean of the frames instead of dividing 0 by ε.
class AllInFocusAccumulator {
 public:
  AllInFocusAccumulator() = default;
  // `tiers`: also keep each pixel's largest fine weight, for the scale selection and the evidence.
  // `coarse_now`: allocate the coarse tier's sums at once (a live capture's memory is fixed at
  // its start); otherwise add_coarse allocates them when first called.
  AllInFocusAccumulator(cv::Size size, double eps, int power = 2, bool tiers = false,
                        bool coarse_now = false);
  void add(const cv::Mat& frame, const cv::Mat& weight);
  // add() in parts: rows [y0, y1) of one frame with their weights (`weight_rows`: y1 − y0 rows,
  // row j for frame row y0 + j; disjoint row ranges may run at once), then frame_added() once the
  // frame's rows are all in.
  void add_rows(const cv::Mat& frame, const cv::Mat& weight_rows, int y0, int y1);
  void frame_added() { ++frames_; }
  // The coarse tier's sums over all the frames added (the same frames, in any order). Needs
  // `tiers`. Rows where every pixel's fine weight reaches `fine_threshold` are skipped (result()
  // with the same threshold never reads them).
  void add_coarse_tier(const std::vector<cv::Mat>& frames, int coarse_d, double fine_threshold,
                       CoarseWeight& work);
  // Whether any pixel's largest fine weight is below `fine_threshold` (TierFloors).
  bool needs_coarse(double fine_threshold) const;
  void merge(const AllInFocusAccumulator& other);  // fine sums of another accumulator (same size)
  // Eq 6.13 per pixel on the fine tier where its largest weight reaches floors.fine_threshold, on
  // the coarse tier elsewhere (threshold ≤ 0 or no coarse sums: fine everywhere).
  // `coarse_fraction` receives the share of pixels on the coarse tier. `evidence` (with `tiers`)
  // receives, per pixel, the share of the chosen tier's largest weight that the sensor noise does
  // not explain, 1 − σ²g/max_i W_i, clamped to [0, 1].
  cv::Mat result(const TierFloors& floors = {}, double* coarse_fraction = nullptr,
                 cv::Mat* evidence = nullptr) const;
  int frames() const { return frames_; }
  // The coarse sums hold every frame the fine ones do.
  bool coarse_ready() const { return coarse_frames_ > 0 && coarse_frames_ == frames_; }
  std::size_t bytes() const {
    return (3 + (max_fine_.empty() ? 0 : 1) + (weighted_coarse_.empty() ? 0 : 3)) * weighted_.total() *
           sizeof(float);
  }

 private:
  void allocate_coarse();
  cv::Mat weighted_, weights_, plain_;
  cv::Mat weighted_coarse_, weights_coarse_, max_fine_, max_coarse_;
  double eps_ = 1e-10;
  int power_ = 2;
  int frames_ = 0;
  int coarse_frames_ = 0;
};

// Eq 6.14's weights of one frame at a time, on the cores in stripes of rows (one per core, at most
// 4, each at least 64 rows), each read with a halo of d/2 + 4 rows so that the filters see the
// pixels they see over the whole frame: the weights are the whole frame's exactly. Each frame's
// rows go into an accumulator at once, frame after frame, so the batch stage and the live path
// (StreamingAllInFocus) sum in the same order and give the same image to the last bit. Buffers
// are allocated at construction.
class StripedFocusWeights {
 public:
  StripedFocusWeights() = default;
  StripedFocusWeights(cv::Size size, int d, bool prefilter);
  // `frame`'s weights, each stripe's rows into `acc` as soon as they are in (then
  // acc.frame_added()); returns the mean weight (the frame's sharpness figure).
  double add(const cv::Mat& frame, AllInFocusAccumulator& acc);
  // `frame`'s weights stripe by stripe: `rows` gets each stripe's output rows [y0, y1) of the frame
  // and their weights (`w`, row j = frame row y0 + j) as soon as they are in, on the core that
  // computed them (the stripes' rows are disjoint).
  void add(const cv::Mat& frame, const std::function<void(int y0, int y1, const cv::Mat& w)>& rows);
  std::size_t bytes() const;

 private:
  struct Stripe {
    int y0 = 0, y1 = 0, a = 0, b = 0;  // output rows [y0, y1) from frame rows [a, b)
    cv::Mat weight, laplacian;
  };
  int d_ = 7;
  bool prefilter_ = false;
  cv::Size size_;
  std::vector<Stripe> stripes_;
};

struct AllInFocusResult {
  cv::Mat image;     // CV_32F, the range of the input
  cv::Mat evidence;  // CV_32F 0..1 (AllInFocusAccumulator::result); empty without the coarse tier
  StageReport report;
};

AllInFocusResult all_in_focus(const std::vector<cv::Mat>& frames, const AllInFocusParams& params);

// The in-focus image composed from the final index: each pixel from the frame nearest its
// sub-frame index (a photomontage, as the thesis's DoG comparison makes), `fallback` where the
// index is NaN. Eq 6.13's weighted mean also blends neighbouring frames where the d×d weights
// straddle a depth edge and each frame's own blur; once the index is right to a frame (after the
// refinements), the nearest frame is sharper (docs/results/sweep/history-2026-12.md). `frames`:
// CV_32F, the index's size; throws PipelineError("frames") otherwise.
cv::Mat compose_at_index(const std::vector<cv::Mat>& frames, const cv::Mat& index, const cv::Mat& fallback);

struct ComposeParams {
  double reach = 1.0;      // frames around the index whose weights count as the index's
  int d = 7;               // eq 6.14's patch
  int power = 2;           // weights W^power
  bool prefilter = false;  // as the in-focus stage chose (noise_to_texture)
  double min_share = 0.5;  // of Σ W^power held by the frames within reach
  double min_evidence = 0.5;
};

// The in-focus image composed from the final index where the pixel's own focus weights agree
// with it, eq 6.13's image (`fallback`) elsewhere: a pixel takes the frame nearest its index
// where the frames within `reach` of it hold at least `min_share` of Σ_i W_i^power (eq 6.14's
// weights) and, when `evidence` is given, where noise does not explain the weights (evidence ≥
// `min_evidence`). Where the index is wrong (a fill across a textureless region, a surface the
// regularisation moved) the nearest frame is visibly blurred and the pixel's weights say so;
// where the texture is below the noise, eq 6.13's mean of several frames is less noisy than any
// one frame. Throws PipelineError("frames") like compose_at_index.
cv::Mat compose_near_index(const std::vector<cv::Mat>& frames, const cv::Mat& index, const cv::Mat& fallback,
                           const cv::Mat& evidence, const ComposeParams& params);

}  // namespace psfcam::pipeline::sweep
