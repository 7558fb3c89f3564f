#include "psfcam/pipeline/sweep/all_in_focus.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <mutex>
#include <opencv2/core/hal/intrin.hpp>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/box_filter.hpp"
#include "psfcam/pipeline/noise.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/index_map.hpp"

namespace psfcam::pipeline::sweep {

void focus_weight(const cv::Mat& frame, int d, cv::Mat& weight, cv::Mat& laplacian, bool prefilter) {
  // eq 6.14: V(∇²P_i(x, d)) = E[L²] − E[L]² over the d×d patch, from the normalised box means of
  // L² and L, both taken in one pass and combined row by row, clamped at 0 (rounding can leave
  // tiny negatives).
  high_pass(frame, laplacian, prefilter);
  weight.create(laplacian.size(), CV_32F);
  box_means({{BoxTerm::Kind::square, &laplacian}, {BoxTerm::Kind::value, &laplacian}}, d,
            [&](int y, int x0, int x1, const float* const* means) {
              const float* sq = means[0];
              const float* m = means[1];
              float* w = weight.ptr<float>(y) + x0;
              for (int x = 0; x < x1 - x0; ++x) w[x] = std::max(sq[x] - m[x] * m[x], 0.0f);
            });
}

cv::Mat focus_weight(const cv::Mat& frame, int d, bool prefilter) {
  cv::Mat w, l;
  focus_weight(frame, d, w, l, prefilter);
  return w;
}

void CoarseWeight::allocate(cv::Size frame_size) {
  const cv::Size half_size((frame_size.width + 1) / 2, (frame_size.height + 1) / 2);
  for (cv::Mat* m : {&weight, &half, &laplacian}) m->create(half_size, CV_32F);
}

void coarse_focus_weight(const cv::Mat& frame, int coarse_d, CoarseWeight& out) {
  cv::pyrDown(frame, out.half, cv::Size(), cv::BORDER_REFLECT);
  focus_weight(out.half, coarse_d, out.weight, out.laplacian, false);
}

void validate(const AllInFocusParams& params) {
  if (params.d < 3 || params.d % 2 == 0)
    throw PipelineError("params.d", "d must be an odd patch size ≥ 3, got " + std::to_string(params.d));
  if (params.coarse_d != 0 && (params.coarse_d < 3 || params.coarse_d % 2 == 0))
    throw PipelineError("params.coarse_d", "coarse_d must be 0 (off) or an odd patch size ≥ 3, got " +
                                               std::to_string(params.coarse_d));
  if (!(params.scale_snr > 0.0))
    throw PipelineError("params.scale_snr", "scale_snr must be > 0, got " + std::to_string(params.scale_snr));
  if (params.power < 1 || params.power > 4)
    throw PipelineError("params.aif_power", "the weight power must be 1..4");
}

double fine_noise_gain(bool prefilter) {
  // The high-pass is linear and shift-invariant: its response to an impulse is its kernel, and
  // white noise of unit variance leaves the sum of the kernel's squares.
  cv::Mat impulse(15, 15, CV_32F, cv::Scalar(0)), response;
  impulse.at<float>(7, 7) = 1.0f;
  high_pass(impulse, response, prefilter);
  return response.dot(response);
}

double coarse_noise_gain() {
  // One half-size output pixel is Σ_k L_k·(B∗n)(2(p+k)): the 5×5 binomial B placed at twice each
  // Laplacian tap's offset. Its squares summed are the output's variance for unit white noise.
  static const double gain = [] {
    const double b[5] = {1 / 16.0, 4 / 16.0, 6 / 16.0, 4 / 16.0, 1 / 16.0};
    const int taps[5][3] = {{0, 0, -4}, {-1, 0, 1}, {1, 0, 1}, {0, -1, 1}, {0, 1, 1}};
    double h[9][9] = {};
    for (const auto& t : taps)
      for (int y = 0; y < 5; ++y)
        for (int x = 0; x < 5; ++x) h[2 + 2 * t[0] + y][2 + 2 * t[1] + x] += t[2] * b[y] * b[x];
    double sum = 0.0;
    for (const auto& row : h)
      for (double v : row) sum += v * v;
    return sum;
  }();
  return gain;
}

TierFloors tier_floors(const AllInFocusParams& params, double sigma) {
  TierFloors f;
  if (params.coarse_d <= 0 || !(sigma > 0.0)) return f;
  f.fine_noise = sigma * sigma * fine_noise_gain(params.prefilter);
  f.coarse_noise = sigma * sigma * coarse_noise_gain();
  f.fine_threshold = params.scale_snr * f.fine_noise;
  return f;
}

double noise_sigma(const cv::Mat& frame) { return measured_noise_sigma(frame); }

bool is_noise_frame(int index, int frame_count) {
  return index == 0 || index == frame_count / 2 || index == frame_count - 1;
}

double stack_noise_sigma(const std::vector<cv::Mat>& frames) {
  if (frames.empty()) throw PipelineError("frames", "noise estimate: empty stack");
  const int n = static_cast<int>(frames.size());
  double s = std::numeric_limits<double>::infinity();
  for (int i = 0; i < n; ++i)
    if (is_noise_frame(i, n)) s = std::min(s, noise_sigma(frames[static_cast<std::size_t>(i)]));
  return s;
}

double noise_to_texture(const std::vector<cv::Mat>& frames, double* sigma) {
  const double s = stack_noise_sigma(frames);
  const std::size_t n = frames.size();
  // The Laplacian's variance from bands of 16 rows every 64 (a quarter of each frame): an estimate
  // of a whole-frame statistic that needs no more (the filter reads the real rows around a band).
  constexpr int kBand = 16, kPeriod = 64;
  std::vector<double> energy(n, 0.0);
  cv::parallel_for_(cv::Range(0, static_cast<int>(n)), [&](const cv::Range& range) {
    cv::Mat lap;
    for (int i = range.start; i < range.end; ++i) {
      const cv::Mat& f = frames[static_cast<std::size_t>(i)];
      double sum = 0.0, sum2 = 0.0, count = 0.0;
      for (int y = 0; y < f.rows; y += kPeriod) {
        cv::Laplacian(f.rowRange(y, std::min(f.rows, y + kBand)), lap, CV_32F, 1, 1.0, 0.0,
                      cv::BORDER_REFLECT);
        sum += cv::sum(lap)[0];
        sum2 += lap.dot(lap);
        count += static_cast<double>(lap.total());
      }
      const double mean = sum / count;
      energy[static_cast<std::size_t>(i)] = std::max(0.0, sum2 / count - mean * mean);
    }
  });
  if (sigma) *sigma = s;
  const double texture = *std::max_element(energy.begin(), energy.end());
  return texture > 0.0 ? fine_noise_gain(false) * s * s / texture : 1.0;
}

AllInFocusAccumulator::AllInFocusAccumulator(cv::Size size, double eps, int power, bool tiers,
                                             bool coarse_now)
    : weighted_(size, CV_32F, cv::Scalar(0)),
      weights_(size, CV_32F, cv::Scalar(0)),
      plain_(size, CV_32F, cv::Scalar(0)),
      eps_(eps),
      power_(power) {
  if (power < 1 || power > 4) throw PipelineError("params.aif_power", "the weight power must be 1..4");
  if (tiers) max_fine_ = cv::Mat(size, CV_32F, cv::Scalar(0));
  if (tiers && coarse_now) allocate_coarse();
}

void AllInFocusAccumulator::allocate_coarse() {
  if (!weighted_coarse_.empty()) return;
  weighted_coarse_ = cv::Mat(weighted_.size(), CV_32F, cv::Scalar(0));
  weights_coarse_ = cv::Mat(weighted_.size(), CV_32F, cv::Scalar(0));
  max_coarse_ = cv::Mat(weighted_.size(), CV_32F, cv::Scalar(0));
}

namespace {

inline float powered(float w, int power) {
  float wp = w;
  for (int p = 1; p < power; ++p) wp *= w;
  return wp;
}

}  // namespace

namespace {

// One row of eq 6.13's sums (and the tiers' running maximum of W). Instantiated for the default
// power 2 so the compiler vectorises the loop without a power loop inside it.
//
// The squared weights four lanes at a time with OpenCV's universal intrinsics (SSE2 here, NEON on
// AArch64): the compiler leaves the maximum's loop scalar. The lanes compute what the scalar loop
// does (v_max(w, mx) keeps mx where w is NaN, as std::max(mx, w) does).
#if CV_SIMD128
inline void add_squared4(const float* f, const cv::v_float32x4& w, float* num, float* den, float* mx) {
  const cv::v_float32x4 fv = cv::v_load(f), wp = w * w;
  cv::v_store(num, cv::v_load(num) + wp * fv);
  cv::v_store(den, cv::v_load(den) + wp);
  if (mx) cv::v_store(mx, cv::v_max(w, cv::v_load(mx)));
}
#endif

template <bool kMax, bool kSquare>
void accumulate_row(const float* f, const float* w, float* num, float* den, float* sum, float* mx, int cols,
                    int power) {
  int x0 = 0;
#if CV_SIMD128
  if constexpr (kSquare) {
    for (; x0 + 4 <= cols; x0 += 4) {
      add_squared4(f + x0, cv::v_load(w + x0), num + x0, den + x0, kMax ? mx + x0 : nullptr);
      cv::v_store(sum + x0, cv::v_load(sum + x0) + cv::v_load(f + x0));
    }
  }
#endif
  for (int x = x0; x < cols; ++x) {
    const float wp = kSquare ? w[x] * w[x] : powered(w[x], power);
    num[x] += wp * f[x];
    den[x] += wp;
    sum[x] += f[x];
    if constexpr (kMax) mx[x] = std::max(mx[x], w[x]);
  }
}

// One row of the coarse tier's sums: the half-size weight wc[x / 2] serves two full-size pixels.
void accumulate_coarse_row(const float* f, const float* wc, float* num, float* den, float* mc, int cols,
                           int power) {
  int x0 = 0;
#if CV_SIMD128
  if (power == 2) {
    for (; x0 + 8 <= cols; x0 += 8) {
      cv::v_float32x4 lo, hi;  // w0 w0 w1 w1, w2 w2 w3 w3
      const cv::v_float32x4 w = cv::v_load(wc + x0 / 2);
      cv::v_zip(w, w, lo, hi);
      add_squared4(f + x0, lo, num + x0, den + x0, mc + x0);
      add_squared4(f + x0 + 4, hi, num + x0 + 4, den + x0 + 4, mc + x0 + 4);
    }
  }
#endif
  for (int x = x0; x < cols; ++x) {
    const float w = wc[x / 2], wp = powered(w, power);
    num[x] += wp * f[x];
    den[x] += wp;
    mc[x] = std::max(mc[x], w);
  }
}

}  // namespace

void AllInFocusAccumulator::add(const cv::Mat& frame, const cv::Mat& weight) {
  add_rows(frame, weight, 0, frame.rows);
  ++frames_;
}

void AllInFocusAccumulator::add_rows(const cv::Mat& frame, const cv::Mat& weight, int y0, int y1) {
  CV_Assert(frame.type() == CV_32FC1 && weight.type() == CV_32FC1 && frame.size() == weighted_.size() &&
            0 <= y0 && y0 <= y1 && y1 <= frame.rows && weight.rows == y1 - y0 && weight.cols == frame.cols);
  // One pass over the rows for W^power, Σ W·F, Σ W and Σ F (and max W for the tiers).
  const bool tiers = !max_fine_.empty(), square = power_ == 2;
  auto row = tiers ? (square ? accumulate_row<true, true> : accumulate_row<true, false>)
                   : (square ? accumulate_row<false, true> : accumulate_row<false, false>);
  for (int y = y0; y < y1; ++y)
    row(frame.ptr<float>(y), weight.ptr<float>(y - y0), weighted_.ptr<float>(y), weights_.ptr<float>(y),
        plain_.ptr<float>(y), tiers ? max_fine_.ptr<float>(y) : nullptr, frame.cols, power_);
}

void AllInFocusAccumulator::add_coarse_tier(const std::vector<cv::Mat>& frames, int coarse_d,
                                            double fine_threshold, CoarseWeight& work) {
  CV_Assert(!max_fine_.empty() && static_cast<int>(frames.size()) == frames_);
  allocate_coarse();
  // The rows with a pixel below the threshold, found once for all the frames.
  const float threshold = static_cast<float>(fine_threshold);
  std::vector<unsigned char> needed(static_cast<std::size_t>(weighted_.rows), 1);
  if (fine_threshold > 0.0)
    for (int y = 0; y < weighted_.rows; ++y) {
      const float* mx = max_fine_.ptr<float>(y);
      needed[static_cast<std::size_t>(y)] =
          std::any_of(mx, mx + weighted_.cols, [&](float v) { return v < threshold; });
    }
  const int power = power_;
  // Two frames' half-size weights at a time, one frame per worker (a half-size frame's filters
  // barely use a second core), then both added row by row in frame order: the coarse sums are
  // those of one frame after the other, whatever the number of workers.
  CoarseWeight second;
  CoarseWeight* const slots[2] = {&work, &second};
  const int n = static_cast<int>(frames.size());
  for (int i = 0; i < n; i += 2) {
    const int m = std::min(2, n - i);
    cv::parallel_for_(cv::Range(0, m), [&](const cv::Range& range) {
      for (int k = range.start; k < range.end; ++k) {
        const cv::Mat& frame = frames[static_cast<std::size_t>(i + k)];
        CV_Assert(frame.type() == CV_32FC1 && frame.size() == weighted_.size());
        coarse_focus_weight(frame, coarse_d, *slots[k]);
      }
    });
    // Each half-size weight serves its 2×2 block of full-size pixels: the weights vary over
    // 2·coarse_d px, far more slowly than the block steps.
    cv::parallel_for_(cv::Range(0, weighted_.rows), [&](const cv::Range& range) {
      for (int y = range.start; y < range.end; ++y) {
        if (!needed[static_cast<std::size_t>(y)]) continue;
        float* num = weighted_coarse_.ptr<float>(y);
        float* den = weights_coarse_.ptr<float>(y);
        float* mc = max_coarse_.ptr<float>(y);
        for (int k = 0; k < m; ++k)
          accumulate_coarse_row(frames[static_cast<std::size_t>(i + k)].ptr<float>(y),
                                slots[k]->weight.ptr<float>(y / 2), num, den, mc, weighted_.cols, power);
      }
    });
  }
  coarse_frames_ = static_cast<int>(frames.size());
}

bool AllInFocusAccumulator::needs_coarse(double fine_threshold) const {
  if (max_fine_.empty() || !(fine_threshold > 0.0) || frames_ == 0) return false;
  double lowest = 0.0;
  cv::minMaxLoc(max_fine_, &lowest);
  return lowest < fine_threshold;
}

void AllInFocusAccumulator::merge(const AllInFocusAccumulator& other) {
  if (other.frames_ == 0) return;
  if (frames_ == 0) {
    other.weighted_.copyTo(weighted_);
    other.weights_.copyTo(weights_);
    other.plain_.copyTo(plain_);
    if (!other.max_fine_.empty()) other.max_fine_.copyTo(max_fine_);
    eps_ = other.eps_;
    power_ = other.power_;
  } else {
    weighted_ += other.weighted_;
    weights_ += other.weights_;
    plain_ += other.plain_;
    if (!max_fine_.empty() && !other.max_fine_.empty()) cv::max(max_fine_, other.max_fine_, max_fine_);
  }
  frames_ += other.frames_;
}

cv::Mat AllInFocusAccumulator::result(const TierFloors& floors, double* coarse_fraction,
                                      cv::Mat* evidence) const {
  if (coarse_fraction) *coarse_fraction = 0.0;
  if (evidence) evidence->release();
  if (frames_ == 0) return cv::Mat();
  const bool tiers = coarse_ready() && floors.fine_threshold > 0.0;
  const bool have_max = !max_fine_.empty();
  const float floor = static_cast<float>(floors.fine_threshold);
  const float noise_fine = static_cast<float>(floors.fine_noise),
              noise_coarse = static_cast<float>(floors.coarse_noise);
  if (evidence && have_max) evidence->create(weighted_.size(), CV_32F);
  std::atomic<long> on_coarse{0};
  // eq 6.13 with ε·mean added to the numerator: (ΣW·F + ε·F̄)/(ΣW + ε) is eq 6.13 wherever the
  // weights are non-negligible and the mean frame where they all vanish.
  const int rows = weighted_.rows, cols = weighted_.cols;
  cv::Mat out(weighted_.size(), CV_32F);
  const float eps = static_cast<float>(eps_);
  const float inv_n = 1.0f / static_cast<float>(frames_);
  cv::parallel_for_(cv::Range(0, rows), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y) {
      const float* num = weighted_.ptr<float>(y);
      const float* den = weights_.ptr<float>(y);
      const float* sum = plain_.ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < cols; ++x) o[x] = (num[x] + eps * sum[x] * inv_n) / (den[x] + eps);
      if (!have_max) continue;
      const float* mx = max_fine_.ptr<float>(y);
      const float* mc = tiers ? max_coarse_.ptr<float>(y) : nullptr;
      const float* cnum = tiers ? weighted_coarse_.ptr<float>(y) : nullptr;
      const float* cden = tiers ? weights_coarse_.ptr<float>(y) : nullptr;
      float* ev = evidence ? evidence->ptr<float>(y) : nullptr;
      long c = 0;
      for (int x = 0; x < cols; ++x) {
        const bool on_fine = !tiers || mx[x] >= floor;
        if (!on_fine) {
          o[x] = (cnum[x] + eps * sum[x] * inv_n) / (cden[x] + eps);
          ++c;
        }
        if (ev) {
          const float peak = on_fine ? mx[x] : mc[x], noise = on_fine ? noise_fine : noise_coarse;
          ev[x] = peak > 0.0f ? std::clamp(1.0f - noise / peak, 0.0f, 1.0f) : 0.0f;
        }
      }
      on_coarse += c;
    }
  });
  if (coarse_fraction) *coarse_fraction = static_cast<double>(on_coarse) / static_cast<double>(out.total());
  return out;
}

StripedFocusWeights::StripedFocusWeights(cv::Size size, int d, bool prefilter)
    : d_(d), prefilter_(prefilter), size_(size) {
  const int rows = size.height;
  const int count = std::clamp(std::min(cv::getNumThreads(), rows / 64), 1, 4);
  // The box filters reach d/2 rows and the high-pass 1 (its 5-tap smoothing, when on, reads the
  // frame's own rows beyond the view); the halo's first row, whose high-pass sees the view's
  // edge, is never read for a kept row.
  const int halo = d / 2 + 4;
  for (int k = 0; k < count; ++k) {
    Stripe st;
    st.y0 = rows * k / count;
    st.y1 = rows * (k + 1) / count;
    st.a = std::max(0, st.y0 - halo);
    st.b = std::min(rows, st.y1 + halo);
    for (cv::Mat* m : {&st.weight, &st.laplacian}) m->create(st.b - st.a, size.width, CV_32F);
    stripes_.push_back(std::move(st));
  }
}

void StripedFocusWeights::add(const cv::Mat& frame,
                              const std::function<void(int, int, const cv::Mat&)>& rows) {
  CV_Assert(frame.type() == CV_32FC1 && frame.size() == size_);
  cv::parallel_for_(
      cv::Range(0, static_cast<int>(stripes_.size())),
      [&](const cv::Range& range) {
        for (int k = range.start; k < range.end; ++k) {
          Stripe& st = stripes_[static_cast<std::size_t>(k)];
          // A view of the frame: the filters read the real rows beyond it, as over the whole frame.
          focus_weight(frame.rowRange(st.a, st.b), d_, st.weight, st.laplacian, prefilter_);
          rows(st.y0, st.y1, st.weight.rowRange(st.y0 - st.a, st.y1 - st.a));
        }
      },
      static_cast<double>(stripes_.size()));
}

double StripedFocusWeights::add(const cv::Mat& frame, AllInFocusAccumulator& acc) {
  // Each stripe's rows go into the sums straight from its own buffer (no whole-frame copy), and
  // its weights' sum into its slot, for the mean.
  std::vector<double> sums(stripes_.size(), 0.0);
  add(frame, [&](int y0, int y1, const cv::Mat& w) {
    acc.add_rows(frame, w, y0, y1);
    for (std::size_t k = 0; k < stripes_.size(); ++k)
      if (stripes_[k].y0 == y0) sums[k] = cv::sum(w)[0];
  });
  acc.frame_added();
  double total = 0.0;
  for (double v : sums) total += v;
  return total / static_cast<double>(size_.area());
}

std::size_t StripedFocusWeights::bytes() const {
  std::size_t n = 0;
  for (const Stripe& st : stripes_) n += 2 * st.weight.total();
  return n * sizeof(float);
}

AllInFocusResult all_in_focus(const std::vector<cv::Mat>& frames, const AllInFocusParams& params) {
  StageTimer timer;
  if (frames.empty()) throw PipelineError("frames", "all-in-focus: empty stack");
  validate(params);
  const cv::Size size = frames.front().size();
  const bool tiers = params.coarse_d > 0;
  const double sigma = tiers && params.noise_sigma < 0.0 ? stack_noise_sigma(frames) : params.noise_sigma;
  // Frame after frame, each on the cores in stripes of rows: the live path's order and result.
  AllInFocusAccumulator total(size, params.eps, params.power, tiers);
  StripedFocusWeights weights(size, params.d, params.prefilter);
  std::vector<double> sharpness(frames.size(), 0.0);
  for (std::size_t i = 0; i < frames.size(); ++i) sharpness[i] = weights.add(frames[i], total);
  AllInFocusResult result;
  double coarse_fraction = 0.0;
  const TierFloors floors = tier_floors(params, sigma);
  // The coarse tier is computed only when some pixel needs it.
  const bool coarse_needed = total.needs_coarse(floors.fine_threshold);
  if (coarse_needed) {
    CoarseWeight work;
    total.add_coarse_tier(frames, params.coarse_d, floors.fine_threshold, work);
  }
  result.image = total.result(floors, &coarse_fraction, &result.evidence);
  if (tiers) {
    result.report.model["coarse_tier_computed"] = coarse_needed;
    result.report.model["coarse_d"] = params.coarse_d;
    result.report.model["scale_snr"] = params.scale_snr;
    result.report.model["scale_rule"] = kCoarseTierRule;
    result.report.metrics["noise_sigma"] = sigma;
    result.report.metrics["fine_threshold"] = floors.fine_threshold;
    result.report.metrics["coarse_fraction"] = coarse_fraction;
  }
  result.report.name = "all_in_focus";
  result.report.model["d"] = params.d;
  result.report.model["eps"] = params.eps;
  result.report.model["weight_power"] = params.power;
  result.report.model["prefilter"] = params.prefilter;
  result.report.metrics["frame_sharpness"] = sharpness;
  result.report.ms = timer.elapsed_ms();
  return result;
}

cv::Mat compose_at_index(const std::vector<cv::Mat>& frames, const cv::Mat& index, const cv::Mat& fallback) {
  if (frames.empty()) throw PipelineError("frames", "compose: empty stack");
  for (const auto& f : frames)
    if (f.type() != CV_32FC1 || f.size() != index.size())
      throw PipelineError("frames", "compose: every frame must be CV_32F of the index map's size");
  if (index.type() != CV_32FC1 || fallback.type() != CV_32FC1 || fallback.size() != index.size())
    throw PipelineError("index", "compose: the index and the fallback image must be CV_32F of one size");
  cv::Mat out(index.size(), CV_32F);
  const int last = static_cast<int>(frames.size()) - 1;
  cv::parallel_for_(cv::Range(0, index.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* e = index.ptr<float>(y);
      const float* fb = fallback.ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < index.cols; ++x) {
        if (std::isnan(e[x])) {
          o[x] = fb[x];
          continue;
        }
        const int f = std::clamp(static_cast<int>(std::lround(e[x])), 0, last);
        o[x] = frames[static_cast<std::size_t>(f)].ptr<float>(y)[x];
      }
    }
  });
  return out;
}

cv::Mat compose_near_index(const std::vector<cv::Mat>& frames, const cv::Mat& index, const cv::Mat& fallback,
                           const cv::Mat& evidence, const ComposeParams& params) {
  if (!(params.reach >= 0.0))
    throw PipelineError("params.aif_compose_reach", "aif_compose_reach must be ≥ 0 frames");
  cv::Mat nearest = compose_at_index(frames, index, fallback);  // checks the inputs; becomes the result
  // Per pixel, Σ W^power over the frames within reach of the index and over all frames.
  cv::Mat near_den(index.size(), CV_32F, cv::Scalar(0)), all_den(index.size(), CV_32F, cv::Scalar(0));
  const float r = static_cast<float>(params.reach);
  // The rounded index once, NaN (no index) far outside every frame's reach: the per-frame loop
  // below is then branch-free arithmetic the compiler vectorises.
  cv::Mat rounded(index.size(), CV_32F);
  cv::parallel_for_(cv::Range(0, index.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* e = index.ptr<float>(y);
      float* q = rounded.ptr<float>(y);
      for (int x = 0; x < index.cols; ++x) q[x] = std::isnan(e[x]) ? 1e9f : std::round(e[x]);
    }
  });
  // Eq 6.14's weights as the in-focus stage computes them, on the cores in stripes of rows.
  StripedFocusWeights weights(index.size(), params.d, params.prefilter);
  const int power = params.power;
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const float fi = static_cast<float>(i);
    weights.add(frames[i], [&](int y0, int y1, const cv::Mat& wrows) {
      for (int y = y0; y < y1; ++y) {
        const float* q = rounded.ptr<float>(y);
        const float* w = wrows.ptr<float>(y - y0);
        float* nd = near_den.ptr<float>(y);
        float* ad = all_den.ptr<float>(y);
        if (power == 2) {
          for (int x = 0; x < index.cols; ++x) {
            const float wp = w[x] * w[x];
            ad[x] += wp;
            nd[x] += std::abs(fi - q[x]) <= r ? wp : 0.0f;
          }
        } else {
          for (int x = 0; x < index.cols; ++x) {
            const float wp = powered(w[x], power);
            ad[x] += wp;
            nd[x] += std::abs(fi - q[x]) <= r ? wp : 0.0f;
          }
        }
      }
    });
  }
  rounded.release();
  const float share = static_cast<float>(params.min_share), min_ev = static_cast<float>(params.min_evidence);
  cv::parallel_for_(cv::Range(0, index.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* nd = near_den.ptr<float>(y);
      const float* ad = all_den.ptr<float>(y);
      const float* fb = fallback.ptr<float>(y);
      const float* ev = evidence.empty() ? nullptr : evidence.ptr<float>(y);
      float* o = nearest.ptr<float>(y);
      for (int x = 0; x < index.cols; ++x) {
        const bool trusted = nd[x] >= share * ad[x] && (!ev || ev[x] >= min_ev);
        o[x] = trusted ? o[x] : fb[x];
      }
    }
  });
  return nearest;
}

}  // namespace psfcam::pipeline::sweep
