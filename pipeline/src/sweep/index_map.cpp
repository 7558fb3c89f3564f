#include "psfcam/pipeline/sweep/index_map.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <opencv2/core/hal/intrin.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/box_filter.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/guided_filter.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"
#include "stripe_argmin.hpp"

namespace psfcam::pipeline::sweep {

void high_pass(const cv::Mat& image, cv::Mat& out, bool prefilter) {
  if (!prefilter) {
    cv::Laplacian(image, out, CV_32F, 1, 1.0, 0.0, cv::BORDER_REFLECT);
    return;
  }
  static const cv::Mat binomial = (cv::Mat_<float>(1, 5) << 1.f / 16, 4.f / 16, 6.f / 16, 4.f / 16, 1.f / 16);
  thread_local cv::Mat smooth;  // reused between calls (the streaming path allocates nothing per frame)
  cv::sepFilter2D(image, smooth, CV_32F, binomial, binomial, cv::Point(-1, -1), 0.0, cv::BORDER_REFLECT);
  cv::Laplacian(smooth, out, CV_32F, 1, 1.0, 0.0, cv::BORDER_REFLECT);
}

namespace {

// One row of 1 − c / √(e·e_ref), and 1 where e·e_ref is not > 0, into `out`. Four lanes at a time
// with OpenCV's universal intrinsics (SSE2 on x86-64, NEON on AArch64; their root and quotient
// are rounded as the scalar ones, so the values do not depend on the lane count).
void ncc_cost_row(float* out, const float* c, const float* e, const float* e_ref, int cols) {
  int x = 0;
#if CV_SIMD128
  const cv::v_float32x4 one = cv::v_setall_f32(1.0f), zero = cv::v_setzero_f32();
  for (; x + 4 <= cols; x += 4) {
    const cv::v_float32x4 norm = cv::v_load(e + x) * cv::v_load(e_ref + x);
    const cv::v_float32x4 textured = norm > zero;
    const cv::v_float32x4 v = one - cv::v_load(c + x) / cv::v_sqrt(cv::v_select(textured, norm, one));
    cv::v_store(out + x, cv::v_select(textured, v, one));
  }
#endif
  for (; x < cols; ++x) {
    const float norm = e[x] * e_ref[x];
    out[x] = norm > 0.0f ? 1.0f - c[x] / std::sqrt(norm) : 1.0f;
  }
}

// The most output rows a stripe of the cost pass takes. Per frame a stripe reads its frame rows,
// writes and reads again its high-pass, cost and guided-filter rows, and its running arg-min keeps
// about ten planes of state; at two stripes per core (256 rows of a 1280×1024 frame) that is about
// 13 MB a stripe, which spills from the caches to memory frame after frame. Stripes of about
// 128 K pixels (102 rows at 1280 columns) keep it near 2 MB, at the price of the halo's rows
// computed twice (r + 2·guided radius = 21 each side with the sweep's defaults). BM_IndexMaps with
// those defaults: 260–274 → 232–235 ms on the 2-core machine, level 0 of a CLI run 182–200 → 155–158 ms.
// 4000-column frames keep 32 rows at least.
int stripe_rows(int cols) { return std::max(32, (128 * 1024) / std::max(1, cols)); }

}  // namespace

ScaleIndexMap index_map_at_scale(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus, int r,
                                 bool prefilter, Similarity similarity, int guided_radius,
                                 double guided_eps) {
  if (frames.empty()) throw PipelineError("frames", "index map: empty stack");
  if (r < 1) throw PipelineError("params.r", "r must be ≥ 1, got " + std::to_string(r));
  const cv::Size size = all_in_focus.size();
  ScaleIndexMap out;
  out.best_frame.create(size, CV_32S);
  out.cost_best.create(size, CV_32F);
  out.cost_before.create(size, CV_32F);
  out.cost_after.create(size, CV_32F);
  out.cost_mean.create(size, CV_32F);
  out.cost_far.create(size, CV_32F);
  const int n = static_cast<int>(frames.size());
  const int window = 2 * r + 1;

  // Rows each stripe reads beyond its own: the costs' window r, the guided filter's two box means
  // (2·guided_radius) and, with the prefilter, the Laplacian of the smoothed rows, which reflects
  // at the read rows' edge (1). A stripe's rows then get the costs the whole image would give them.
  const int halo = r + 2 * std::max(0, guided_radius) + (prefilter ? 1 : 0);
  detail::for_each_stripe(
      size.height, halo,
      [&](const detail::Stripe& st) {
        const cv::Range read(st.read_begin, st.read_end);
        const int off = st.begin - st.read_begin;
        const int cols = size.width;
        std::optional<GreyGuidedFilter> guided;
        if (guided_radius > 0) guided.emplace(all_in_focus.rowRange(read), guided_radius, guided_eps);
        // Filters on a row range of the full image read the real rows beyond it (no isolated border).
        cv::Mat hp_ref, hp, cost[2];
        detail::StripeArgmin argmin(out, st, cols, true);
        cv::Mat ref_energy;
        high_pass(all_in_focus.rowRange(read), hp_ref, prefilter);
        const bool ncc = similarity == Similarity::ncc;
        if (ncc) box_mean_of_squares(hp_ref, ref_energy, window);
        // Frame i's cost slice over the read rows into `c`.
        const auto frame_cost = [&](int i, cv::Mat& c) {
          high_pass(frames[static_cast<std::size_t>(i)].rowRange(read), hp, prefilter);
          c.create(hp.size(), CV_32F);
          if (ncc) {
            // 1 − the normalised correlation of H(F_i) and H(I) over the window, from the window's
            // means of H(F_i)·H(I) and H(F_i)² (one pass). A frame that holds less texture than I in
            // that band scores as badly as one that holds more.
            box_means({{BoxTerm::Kind::product, &hp, &hp_ref}, {BoxTerm::Kind::square, &hp}}, window,
                      [&](int y, int x0, int x1, const float* const* means) {
                        // Every row read, not only the stripe's own: the guided filter averages the
                        // halo's costs into the stripe's rows.
                        ncc_cost_row(c.ptr<float>(y) + x0, means[0], means[1], ref_energy.ptr<float>(y) + x0,
                                     x1 - x0);
                      });
          } else {
            // The window's mean of |H(F_i) − H(I)|.
            box_means({{BoxTerm::Kind::abs_difference, &hp, &hp_ref}}, window,
                      [&](int y, int x0, int x1, const float* const* means) {
                        std::copy(means[0], means[0] + (x1 - x0), c.ptr<float>(y) + x0);
                      });
          }
          if (guided) guided->filter(c, c);
        };
        // Eq 6.15's running argmin over the frames, two frames to a pass over its state.
        int i = 0;
        for (; i + 1 < n; i += 2) {
          frame_cost(i, cost[0]);
          frame_cost(i + 1, cost[1]);
          argmin.add_two(i, cost[0], cost[1], off);
        }
        if (i < n) {
          frame_cost(i, cost[0]);
          argmin.add(i, cost[0], off);
        }
        argmin.finish(n);
      },
      stripe_rows(size.width));
  return out;
}

namespace {

// One pixel of minimum_contrast: (far − best)/far, against the mean where no far cost is known.
inline float contrast_at(float best, float mean, const float* far, int x) {
  const float ref = far && std::isfinite(far[x]) ? far[x] : mean;
  return ref > 0.0f ? std::clamp((ref - best) / ref, 0.0f, 1.0f) : 0.0f;
}

// One pixel of resolves_index: the curvature of the parabola through the three costs (at an end
// of the stack the one neighbour gives the symmetric parabola through it) against the minimum.
inline bool resolves_at(float best, float before, float after, float half_tau2, float rise_min) {
  float c = 0.0f;
  if (std::isfinite(before) && std::isfinite(after))
    c = before - 2.0f * best + after;
  else if (std::isfinite(before))
    c = 2.0f * (before - best);
  else if (std::isfinite(after))
    c = 2.0f * (after - best);
  return c * half_tau2 >= rise_min * best && c > 0.0f;
}

}  // namespace

cv::Mat minimum_contrast(const ScaleIndexMap& scale) {
  cv::Mat out(scale.cost_best.size(), CV_32F);
  cv::parallel_for_(cv::Range(0, out.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* b = scale.cost_best.ptr<float>(y);
      const float* m = scale.cost_mean.ptr<float>(y);
      const float* far = scale.cost_far.empty() ? nullptr : scale.cost_far.ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < out.cols; ++x) o[x] = contrast_at(b[x], m[x], far, x);
    }
  });
  return out;
}

int supported_levels(cv::Size size, int k, int r) {
  const int min_side = 4 * (2 * r + 1);
  int levels = 1;
  int side = std::min(size.width, size.height);
  while (levels < k && side / 2 >= min_side) {
    side /= 2;
    ++levels;
  }
  return levels;
}

cv::Mat resolves_index(const ScaleIndexMap& scale, double tau, double min_rise) {
  cv::Mat out(scale.best_frame.size(), CV_8U);
  const float half_tau2 = static_cast<float>(0.5 * tau * tau);
  const float rise_min = static_cast<float>(min_rise);
  const int cols = out.cols;
  cv::parallel_for_(cv::Range(0, out.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* b = scale.cost_best.ptr<float>(y);
      const float* bb = scale.cost_before.ptr<float>(y);
      const float* ba = scale.cost_after.ptr<float>(y);
      unsigned char* o = out.ptr<unsigned char>(y);
      for (int x = 0; x < cols; ++x) o[x] = resolves_at(b[x], bb[x], ba[x], half_tau2, rise_min) ? 255 : 0;
    }
  });
  return out;
}

double level_agreement(const cv::Mat& level0, const cv::Mat& level, double tau) {
  const float t = static_cast<float>(tau);
  std::atomic<long> both{0}, agree{0};
  cv::parallel_for_(cv::Range(0, level0.rows), [&](const cv::Range& range) {
    long b = 0, a = 0;
    for (int y = range.start; y < range.end; ++y) {
      const float* m0 = level0.ptr<float>(y);
      const float* ml = level.ptr<float>(y);
      for (int x = 0; x < level0.cols; ++x) {
        if (std::isnan(m0[x]) || std::isnan(ml[x])) continue;
        ++b;
        a += std::abs(m0[x] - ml[x]) < t;
      }
    }
    both += b;
    agree += a;
  });
  return both > 0 ? static_cast<double>(agree) / static_cast<double>(both) : 0.0;
}

cv::Mat merge_consistent(const std::vector<cv::Mat>& level_maps, double tau) {
  if (level_maps.empty()) throw PipelineError("levels", "merge: no index maps");
  const cv::Mat& base = level_maps.front();
  cv::Mat out(base.size(), CV_32F);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float t = static_cast<float>(tau);
  const int cols = base.cols;
  const std::size_t levels = level_maps.size();
  cv::parallel_for_(cv::Range(0, base.rows), [&](const cv::Range& range) {
    std::vector<const float*> rows(levels);
    for (int y = range.start; y < range.end; ++y) {
      for (std::size_t l = 0; l < levels; ++l) rows[l] = level_maps[l].ptr<float>(y);
      float* o = out.ptr<float>(y);
      for (int x = 0; x < cols; ++x) {
        const float m0 = rows[0][x];
        float lo = m0, hi = m0;
        for (std::size_t l = 1; l < levels; ++l) {
          const float v = rows[l][x];
          if (std::isnan(v)) continue;  // this level abstains here
          lo = std::min(lo, v);
          hi = std::max(hi, v);
        }
        // eq 6.17: keep M_0 where the levels that take part agree to within τ.
        o[x] = !std::isnan(m0) && hi - lo < t ? m0 : nan;
      }
    }
  });
  return out;
}

int keep_level0_beside_reliable(cv::Mat& reliable, const cv::Mat& level0, int r, double tau) {
  const float big = std::numeric_limits<float>::max();
  const cv::Mat missing = reliable != reliable;
  cv::Mat lo = reliable.clone(), hi = reliable.clone();
  lo.setTo(big, missing);
  hi.setTo(-big, missing);
  const cv::Mat window = cv::getStructuringElement(cv::MORPH_RECT, cv::Size(2 * r + 1, 2 * r + 1));
  cv::erode(lo, lo, window);   // smallest reliable index in the window
  cv::dilate(hi, hi, window);  // largest
  const float t = static_cast<float>(tau);
  std::atomic<int> kept{0};
  cv::parallel_for_(cv::Range(0, reliable.rows), [&](const cv::Range& range) {
    int k = 0;
    for (int y = range.start; y < range.end; ++y) {
      float* out = reliable.ptr<float>(y);
      const float* l0 = level0.ptr<float>(y);
      const float* a = lo.ptr<float>(y);
      const float* b = hi.ptr<float>(y);
      for (int x = 0; x < reliable.cols; ++x) {
        if (!std::isnan(out[x]) || std::isnan(l0[x])) continue;
        if (std::abs(l0[x] - a[x]) < t || std::abs(l0[x] - b[x]) < t) {
          out[x] = l0[x];
          ++k;
        }
      }
    }
    kept += k;
  });
  return kept;
}

namespace {

// Level 0 is the index D0 keeps: where it cannot resolve τ frames, where its minimum is not
// distinct (minimum_contrast: no texture, or two depths in the window) or where noise explains
// the in-focus weights (evidence), it is not reliable. Coarser levels are judged against the
// remaining pixels only.
cv::Mat reliable_level0(const ScaleIndexMap& full, const cv::Mat& full_index, const IndexMapParams& params,
                        const cv::Mat& evidence) {
  // One pass over the planes (resolves_index, minimum_contrast and the evidence, each compared as
  // OpenCV compares a float image with a threshold: in float) instead of a mask and a copy each.
  cv::Mat level0(full_index.size(), CV_32F);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float half_tau2 = static_cast<float>(0.5 * params.tau * params.tau);
  const float rise_min = static_cast<float>(params.min_rise);
  const float min_contrast = static_cast<float>(params.min_contrast);
  const float min_evidence = static_cast<float>(params.min_evidence);
  cv::parallel_for_(cv::Range(0, level0.rows), [&](const cv::Range& range) {
    for (int y = range.start; y < range.end; ++y) {
      const float* idx = full_index.ptr<float>(y);
      const float* b = full.cost_best.ptr<float>(y);
      const float* bb = full.cost_before.ptr<float>(y);
      const float* ba = full.cost_after.ptr<float>(y);
      const float* m = full.cost_mean.ptr<float>(y);
      const float* far = full.cost_far.empty() ? nullptr : full.cost_far.ptr<float>(y);
      const float* ev = evidence.empty() ? nullptr : evidence.ptr<float>(y);
      float* o = level0.ptr<float>(y);
      for (int x = 0; x < level0.cols; ++x) {
        const bool kept = resolves_at(b[x], bb[x], ba[x], half_tau2, rise_min) &&
                          !(contrast_at(b[x], m[x], far, x) < min_contrast) && !(ev && ev[x] < min_evidence);
        o[x] = kept ? idx[x] : nan;
      }
    }
  });
  return level0;
}

// What the stage reports per level, from level 0: the share of pixels each level computed abstains
// at, the size of each level used, each coarser level's agreement with level 0, and why the
// pyramid stopped before the coarsest supported level.
struct LevelRecord {
  nlohmann::json abstained = nlohmann::json::array();
  nlohmann::json sizes = nlohmann::json::array();
  nlohmann::json agreement = nlohmann::json::array();
  std::string stop_reason;
};

// Adds the coarser levels' index maps (each the frames and the in-focus image reduced once more),
// upsampled to full size, to `out.level_maps`, while each agrees with level 0 on
// min_level_agreement of the pixels both resolve.
void add_coarser_levels(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus,
                        const IndexMapParams& params, int levels_supported, std::vector<cv::Mat> level1,
                        MultiScaleIndex& out, LevelRecord& record) {
  const cv::Size size = all_in_focus.size();
  std::vector<cv::Mat> level_frames;
  cv::Mat level_ref = all_in_focus;
  const std::vector<cv::Mat>* current = &frames;
  for (int l = 1; l < levels_supported; ++l) {
    if (l == 1 && !level1.empty()) {
      level_frames = std::move(level1);
    } else {
      std::vector<cv::Mat> next(current->size());
      cv::parallel_for_(cv::Range(0, static_cast<int>(next.size())), [&](const cv::Range& range) {
        for (int i = range.start; i < range.end; ++i)
          cv::pyrDown((*current)[static_cast<std::size_t>(i)], next[static_cast<std::size_t>(i)]);
      });
      level_frames = std::move(next);
    }
    current = &level_frames;
    cv::pyrDown(level_ref, level_ref);
    const ScaleIndexMap scale =
        index_map_at_scale(level_frames, level_ref, params.r, false, params.similarity);
    cv::Mat level = refine_subframe(scale);
    const cv::Mat resolves = resolves_index(scale, params.tau, params.min_rise);
    record.abstained.push_back(1.0 - cv::countNonZero(resolves) / static_cast<double>(level.total()));
    level.setTo(std::numeric_limits<float>::quiet_NaN(), resolves == 0);
    cv::Mat up;
    // Nearest neighbour: the coarse index is not blended across a depth edge before the check.
    cv::resize(level, up, size, 0, 0, cv::INTER_NEAREST);
    const double agrees = level_agreement(out.level_maps.front(), up, params.tau);
    record.agreement.push_back(agrees);
    if (agrees < params.min_level_agreement) {
      // Each level halves the blur change per frame in its pixels; once registration error and
      // noise outweigh it, this level's minima are mostly wrong, and every coarser level's more so.
      record.stop_reason =
          "level " + std::to_string(l) + " agrees with level 0 on " + std::to_string(agrees) +
          " of the pixels both resolve (< min_level_agreement): it cannot resolve tau frames";
      break;
    }
    out.level_maps.push_back(up);
    record.sizes.push_back({level_ref.cols, level_ref.rows});
    out.levels_used = l + 1;
  }
}

// The stage's model choices and measured figures.
void report_index_maps(MultiScaleIndex& out, const IndexMapParams& params, const LevelRecord& record,
                       cv::Size size, int levels_supported, int kept, bool with_evidence) {
  const double total = static_cast<double>(size.area());
  const double reliable = static_cast<double>(cv::countNonZero(out.reliable == out.reliable));
  out.report.model["levels_requested"] = params.k;
  out.report.model["levels_supported"] = levels_supported;
  out.report.model["levels_used"] = out.levels_used;
  out.report.model["levels_reason"] =
      "coarsest level keeps ≥ 4·(2r+1) = " + std::to_string(4 * (2 * params.r + 1)) +
      " px on the shorter side (its window spans at most a quarter of the image)" +
      (record.stop_reason.empty() ? std::string() : "; " + record.stop_reason);
  out.report.model["min_level_agreement"] = params.min_level_agreement;
  out.report.metrics["level_agreement_with_level0"] = record.agreement;
  out.report.model["level_sizes"] = record.sizes;
  out.report.model["r"] = params.r;
  out.report.model["high_pass"] =
      params.prefilter ? "binomial 5-tap smoothing, then the 3x3 Laplacian (level 0)" : "3x3 Laplacian";
  out.report.model["similarity"] =
      params.similarity == Similarity::ncc
          ? "1 - normalised correlation of the high-passed frame and in-focus image"
          : "mean |high-passed frame - high-passed in-focus image|";
  out.report.model["tau"] = params.tau;
  out.report.model["min_contrast"] = params.min_contrast;
  out.report.model["min_rise"] = params.min_rise;
  if (with_evidence) out.report.model["min_evidence"] = params.min_evidence;
  out.report.model["abstain_rule"] =
      "a level takes part in eq 6.17 at a pixel only where its cost parabola rises by >= min_rise x "
      "S_best within +-tau frames of the minimum (level 0 must, or the pixel is unreliable)";
  out.report.metrics["abstained_fraction_per_level"] = record.abstained;
  out.report.metrics["reliable_fraction"] = reliable / total;
  out.report.metrics["level0_kept_beside_reliable_fraction"] = kept / total;
  out.report.model["edge_keep"] = params.keep_level0_at_edges;
}

}  // namespace

namespace {

// Whether `level1` holds one reduction (cv::pyrDown's size and type) per frame.
bool usable_level1(const std::vector<cv::Mat>& level1, const std::vector<cv::Mat>& frames) {
  if (level1.size() != frames.size() || frames.empty()) return false;
  const cv::Size want((frames.front().cols + 1) / 2, (frames.front().rows + 1) / 2);
  return std::all_of(level1.begin(), level1.end(),
                     [&](const cv::Mat& m) { return m.size() == want && m.type() == CV_32FC1; });
}

}  // namespace

MultiScaleIndex multiscale_index_maps(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus,
                                      const IndexMapParams& params, const cv::Mat& evidence,
                                      std::vector<cv::Mat> level1) {
  StageTimer timer;
  if (params.k < 1) throw PipelineError("params.k", "k must be ≥ 1, got " + std::to_string(params.k));
  if (!(params.tau > 0.0))
    throw PipelineError("params.tau", "tau must be > 0, got " + std::to_string(params.tau));
  MultiScaleIndex out;
  out.report.name = "index_maps";
  const cv::Size size = all_in_focus.size();
  const int levels_supported = supported_levels(size, params.k, params.r);
  out.levels_used = 1;

  out.full = index_map_at_scale(frames, all_in_focus, params.r, params.prefilter, params.similarity,
                                params.guided_radius, params.guided_eps);
  out.report.metrics["level0_costs_ms"] = timer.elapsed_ms();
  out.full_index = refine_subframe(out.full);
  out.level_maps.push_back(reliable_level0(out.full, out.full_index, params, evidence));
  out.report.metrics["level0_ms"] = timer.elapsed_ms();
  LevelRecord record;
  record.abstained.push_back(1.0 - cv::countNonZero(out.level_maps[0] == out.level_maps[0]) /
                                       static_cast<double>(size.area()));
  record.sizes.push_back({size.width, size.height});
  if (!usable_level1(level1, frames)) level1.clear();
  out.report.model["level1_frames"] = level1.empty() ? "reduced here" : "the stabiliser's reductions";
  add_coarser_levels(frames, all_in_focus, params, levels_supported, std::move(level1), out, record);
  out.report.metrics["levels_ms"] = timer.elapsed_ms();

  out.reliable = merge_consistent(out.level_maps, params.tau);
  int kept = 0;
  if (params.keep_level0_at_edges && out.levels_used > 1)
    kept = keep_level0_beside_reliable(out.reliable, out.level_maps.front(), params.r, params.tau);
  report_index_maps(out, params, record, size, levels_supported, kept, !evidence.empty());
  out.report.ms = timer.elapsed_ms();
  return out;
}

}  // namespace psfcam::pipeline::sweep
