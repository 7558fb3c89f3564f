#include "psfcam/pipeline/sweep/edge_refine.hpp"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/box_filter.hpp"
#include "psfcam/pipeline/confidence_spread.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/dog_baseline.hpp"

namespace psfcam::pipeline::sweep {
namespace {

constexpr int kCandidates = 5;
constexpr float kKeep = std::numeric_limits<float>::quiet_NaN();  // a decision to keep the own index

struct Undecided {
  int x = 0;
  std::array<float, kCandidates> value{};  // NaN: no candidate
  float best_measure = -1.0f;
  float own_measure = -1.0f;  // value[0]'s: the pixel's own index
  float own_context = -1.0f;  // the own frame's context (LocalMeasure), −1 where none
  float chosen = std::numeric_limits<float>::quiet_NaN();
};

void check_inputs(const std::vector<cv::Mat>& frames, const cv::Mat& index) {
  if (index.type() != CV_32FC1) throw PipelineError("index", "index refinement needs a CV_32F index map");
  if (frames.empty()) throw PipelineError("frames", "index refinement: empty stack");
  for (const auto& f : frames)
    if (f.type() != CV_32FC1 || f.size() != index.size())
      throw PipelineError("frames", "index refinement: every frame must be CV_32F of the index map's size");
}

// The |DoG| focus measure over a Gaussian window (dog_focus_measure): smooth enough for weak
// texture, but a strong edge within about 2σ + 4 px outweighs the texture at the pixel.
struct DogMeasure {
  double sigma;
  int halo() const { return static_cast<int>(std::ceil(4.0 * (2.0 + sigma))) + 1; }
  void operator()(const cv::Mat& roi, cv::Mat& measure, cv::Mat*) const {
    measure = dog_focus_measure(roi, DogParams{1.0, 2.0, sigma, 1});
  }
};

// The pixel's own |Laplacian|: the least of the four 3×3 means of the 3×3 Laplacian's magnitude
// centred one pixel diagonally away (together they cover the 5×5 around it). An edge 2 px away
// or further reaches at most three of them, so the quadrant on the pixel's own side decides.
// `wide`: the four 5×5 means centred 2 px diagonally away (the 9×9 around it), which an edge 3 px
// away misses in one quadrant; but near a step between two textured surfaces every candidate frame
// has a blurred quadrant there, so refine_local_edges lets them decide only where the own index
// was borrowed. `context`, computed for the pixel's own index only, is the mean |Laplacian| over
// the (2·radius+1)² window eq 6.16 compared: far above the measure, something other than the
// pixel filled the window that chose that index.
struct LocalMeasure {
  int radius;
  bool wide = false;
  int halo() const { return std::max(wide ? 5 : 3, radius + 1) + 1; }
  void operator()(const cv::Mat& roi, cv::Mat& measure, cv::Mat* context) const {
    const int box = wide ? 5 : 3, shift = box / 2;
    cv::Mat lap, mean, padded, upper;
    cv::Laplacian(roi, lap, CV_32F, 1, 1.0, 0.0, cv::BORDER_REFLECT);
    lap = cv::abs(lap);
    cv::blur(lap, mean, {box, box}, {-1, -1}, cv::BORDER_REFLECT);
    cv::copyMakeBorder(mean, padded, shift, shift, shift, shift, cv::BORDER_REPLICATE);
    const cv::Size size = roi.size();
    cv::min(padded(cv::Rect({0, 0}, size)), padded(cv::Rect({2 * shift, 0}, size)), upper);
    cv::min(padded(cv::Rect({0, 2 * shift}, size)), padded(cv::Rect({2 * shift, 2 * shift}, size)), measure);
    cv::min(upper, measure, measure);
    if (context) box_mean(lap, *context, 2 * radius + 1);
  }
};

// Sets each pixel `gather(y, row)` lists (value[0] its own index) to what `decide(pixel)` returns
// (kKeep: its own index). It sees, for the candidates' (rounded) frames, the own and the largest
// `measure` at the pixel, the candidate with the largest, and the own frame's context where the
// measure gives one. The measure is computed one frame at a time, per stripe, over the box of the
// pixels that name that frame, and each frame visits only the candidates that name it. Returns
// {pixels listed, pixels changed}.
template <typename Measure, typename Gather, typename Decide>
std::pair<long, long> choose_sharpest(const std::vector<cv::Mat>& frames, const Measure& measure_of,
                                      cv::Mat& index, const Gather& gather, const Decide& decide) {
  const int rows = index.rows, cols = index.cols, n = static_cast<int>(frames.size());
  const int halo = measure_of.halo();
  std::atomic<long> decided_px{0}, changed_px{0};
  detail::for_each_stripe(rows, 0, [&](const detail::Stripe& st) {
    std::vector<Undecided> listed, row;
    std::vector<int> row_of;  // listed[i]'s row
    // Per frame, the box of the pixels whose candidates name it (its measure is computed there
    // only) and those candidates, as listed index × 8 + candidate, in row, column, candidate order.
    std::vector<int> first_row(static_cast<std::size_t>(n), rows), last_row(static_cast<std::size_t>(n), -1);
    std::vector<int> first_col(static_cast<std::size_t>(n), cols), last_col(static_cast<std::size_t>(n), -1);
    std::vector<unsigned char> owns(static_cast<std::size_t>(n), 0);  // some pixel's own index names it
    std::vector<std::vector<std::uint32_t>> naming(static_cast<std::size_t>(n));
    for (int y = st.begin; y < st.end; ++y) {
      row.clear();
      gather(y, row);
      for (const auto& p : row) {
        const auto i = static_cast<std::uint32_t>(listed.size());
        for (std::size_t c = 0; c < p.value.size(); ++c) {
          const float v = p.value[c];
          if (std::isnan(v)) continue;
          const auto f = static_cast<std::size_t>(std::clamp(static_cast<int>(std::lround(v)), 0, n - 1));
          first_row[f] = std::min(first_row[f], y);
          last_row[f] = std::max(last_row[f], y);
          first_col[f] = std::min(first_col[f], p.x);
          last_col[f] = std::max(last_col[f], p.x);
          if (c == 0) owns[f] = 1;
          naming[f].push_back(i * 8u + static_cast<std::uint32_t>(c));
        }
        listed.push_back(p);
        row_of.push_back(y);
      }
    }
    decided_px += static_cast<long>(listed.size());
    if (listed.empty()) return;
    cv::Mat measure, context;
    for (int f = 0; f < n; ++f) {
      const int y0 = first_row[static_cast<std::size_t>(f)], y1 = last_row[static_cast<std::size_t>(f)];
      if (y1 < y0) continue;
      const int read0 = std::max(0, y0 - halo), read1 = std::min(rows, y1 + 1 + halo);
      const int col0 = std::max(0, first_col[static_cast<std::size_t>(f)] - halo);
      const int col1 = std::min(cols, last_col[static_cast<std::size_t>(f)] + 1 + halo);
      const bool own = owns[static_cast<std::size_t>(f)] != 0;
      measure_of(frames[static_cast<std::size_t>(f)](cv::Rect(col0, read0, col1 - col0, read1 - read0)),
                 measure, own ? &context : nullptr);
      const bool with_context = own && !context.empty();
      for (const std::uint32_t entry : naming[static_cast<std::size_t>(f)]) {
        Undecided& p = listed[entry / 8u];
        const std::size_t c = entry % 8u;
        const int y = row_of[entry / 8u] - read0, x = p.x - col0;
        const float m = measure.at<float>(y, x);
        if (c == 0) {
          p.own_measure = m;
          if (with_context) p.own_context = context.at<float>(y, x);
        }
        if (m > p.best_measure) {
          p.best_measure = m;
          p.chosen = p.value[c];
        }
      }
    }
    long changed = 0;
    for (std::size_t i = 0; i < listed.size(); ++i) {
      const Undecided& p = listed[i];
      float* o = index.ptr<float>(row_of[i]);
      const float v = decide(p);  // kKeep (NaN): the own index stays
      if (std::isnan(v) || v == o[p.x]) continue;
      o[p.x] = v;
      ++changed;
    }
    changed_px += changed;
  });
  return {decided_px.load(), changed_px.load()};
}

// Where the index spans more than `min_range` frames over the (2·radius+1)² window, NaN left out:
// CV_8U, 255 there. The index is quantised to 256 levels over its range for the window's min and
// max (8-bit morphology, a quarter of the float maps' memory), so the span is exact to a quantum,
// (max − min)/255 frames; `q`, `lo` and `hi` are work buffers, reused between calls.
void edge_zone_mask(const cv::Mat& index, int radius, double min_range, cv::Mat& zone, cv::Mat& q,
                    cv::Mat& lo, cv::Mat& hi) {
  const cv::Mat finite = index == index;
  double lowest = 0.0, highest = 0.0;
  zone.create(index.size(), CV_8U);
  if (cv::countNonZero(finite) == 0) {
    zone.setTo(0);
    return;
  }
  cv::minMaxLoc(index, &lowest, &highest, nullptr, nullptr, finite);
  const double step = highest > lowest ? (highest - lowest) / 255.0 : 1.0;
  index.convertTo(q, CV_8U, 1.0 / step, -lowest / step);  // rounds and saturates
  q.copyTo(lo);
  q.copyTo(hi);
  lo.setTo(255, ~finite);  // a NaN lowers no window's minimum and raises no maximum
  hi.setTo(0, ~finite);
  const cv::Mat window = cv::getStructuringElement(cv::MORPH_RECT, {2 * radius + 1, 2 * radius + 1});
  cv::erode(lo, lo, window, {-1, -1}, 1, cv::BORDER_REPLICATE);
  cv::dilate(hi, hi, window, {-1, -1}, 1, cv::BORDER_REPLICATE);
  cv::subtract(hi, lo, q, cv::noArray(), CV_8U);  // saturates at 0 where a window holds no number
  cv::compare(q, min_range / step, zone, cv::CMP_GT);
}

// Gathers the pixels of `zone` (and, with `only`, non-zero there) that hold a number, with their
// candidates: own and ±radius px in x and y. A candidate in the own index's (rounded) frame has the
// own measure and can never win, so it is left out, and a pixel with no other candidate is not
// listed (on a filled, smoothly varying index most of the zone's pixels are such).
auto edge_zone(const cv::Mat& index, const cv::Mat& zone, int radius, const cv::Mat* only = nullptr) {
  return [&index, &zone, radius, only](int y, std::vector<Undecided>& row) {
    const int rows = index.rows, cols = index.cols;
    const float* e = index.ptr<float>(y);
    const unsigned char* z = zone.ptr<unsigned char>(y);
    const unsigned char* in = only ? only->ptr<unsigned char>(y) : nullptr;
    for (int x = 0; x < cols; ++x) {
      if (!z[x] || (in && !in[x]) || std::isnan(e[x])) continue;
      Undecided p;
      p.x = x;
      p.value = {e[x], index.at<float>(std::max(0, y - radius), x),
                 index.at<float>(std::min(rows - 1, y + radius), x), e[std::max(0, x - radius)],
                 e[std::min(cols - 1, x + radius)]};
      const long own = std::lround(e[x]);
      bool any = false;
      for (std::size_t c = 1; c < p.value.size(); ++c) {
        if (std::isnan(p.value[c])) continue;
        if (std::lround(p.value[c]) == own)
          p.value[c] = std::numeric_limits<float>::quiet_NaN();
        else
          any = true;
      }
      if (any) row.push_back(p);
    }
  };
}

// The standard deviation of `measure` over white noise of std `noise_sigma`: measured once on a
// fixed-seed patch, since it depends on the measure's correlation length.
template <typename Measure>
double noise_measure_std(const Measure& measure, double noise_sigma) {
  cv::Mat noise(160, 160, CV_32F);
  cv::RNG rng(12345);
  rng.fill(noise, cv::RNG::NORMAL, 0.0, 1.0);
  cv::Mat m;
  measure(noise, m, nullptr);
  const int b = measure.halo();
  cv::Scalar mean, std;
  cv::meanStdDev(m(cv::Rect(b, b, 160 - 2 * b, 160 - 2 * b)), mean, std);
  return noise_sigma * std[0];
}

}  // namespace

EdgeRefineResult refine_depth_edges(const std::vector<cv::Mat>& frames, const cv::Mat& index,
                                    const EdgeRefineParams& params) {
  StageTimer timer;
  if (params.radius < 0) throw PipelineError("params.edge_refine", "edge_refine must be ≥ 0 px (0 = off)");
  if (!(params.sigma > 0.0))
    throw PipelineError("params.edge_refine_sigma", "edge_refine_sigma must be > 0 px");
  if (!(params.min_range > 0.0))
    throw PipelineError("params.edge_refine_range", "edge_refine_range must be > 0 frames");
  check_inputs(frames, index);

  EdgeRefineResult out;
  out.index = index.clone();
  out.report.name = "edge_refine";
  out.report.model = {{"rule",
                       "where the index spans > range frames within (2·radius+1)², the candidate index (own, "
                       "±radius px in x and y) whose frame has the largest |DoG| measure at the pixel"},
                      {"radius_px", params.radius},
                      {"sigma_px", params.sigma},
                      {"range_frames", params.min_range}};
  if (params.radius == 0) {
    out.report.model["off"] = true;
    out.report.ms = timer.elapsed_ms();
    return out;
  }

  const int rows = index.rows, cols = index.cols;
  cv::Mat zone_mask, q, lo, hi;
  edge_zone_mask(index, params.radius, params.min_range, zone_mask, q, lo, hi);
  const auto [zone, changed] =
      choose_sharpest(frames, DogMeasure{params.sigma}, out.index, edge_zone(index, zone_mask, params.radius),
                      [](const Undecided& p) { return p.best_measure > p.own_measure ? p.chosen : kKeep; });
  const double total = static_cast<double>(rows) * cols;
  out.report.metrics["edge_fraction"] = static_cast<double>(zone) / total;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed) / total;
  out.report.ms = timer.elapsed_ms();
  return out;
}

namespace {

// Throws for a parameter of the local passes (or of the edge zone they share) out of range.
void check_local_params(const EdgeRefineParams& params) {
  if (params.local_passes < 0)
    throw PipelineError("params.edge_local", "edge_local must be ≥ 0 passes (0 = off)");
  if (params.wide_passes < 0)
    throw PipelineError("params.edge_local_wide", "edge_local_wide must be ≥ 0 passes (0 = off)");
  if (!(params.local_z >= 0.0))
    throw PipelineError("params.edge_local_z", "edge_local_z must be ≥ 0 standard deviations");
  if (!(params.local_context > 0.0))
    throw PipelineError("params.edge_local_context", "edge_local_context must be > 0");
  if (!(params.wide_context > 0.0))
    throw PipelineError("params.edge_local_wide_context", "edge_local_wide_context must be > 0");
  if (params.radius < 0) throw PipelineError("params.edge_refine", "edge_refine must be ≥ 0 px (0 = off)");
  if (!(params.min_range > 0.0))
    throw PipelineError("params.edge_refine_range", "edge_refine_range must be > 0 frames");
}

// The local pass's rule and settings, as report.json records them.
nlohmann::json local_edges_model(const EdgeRefineParams& params, bool wide, int passes_asked) {
  return {
      {"rule", wide ? "where the index spans > range frames within (2·radius+1)² and the own frame's mean "
                      "|Laplacian| over that window exceeds context × (its wide least-quadrant "
                      "measure + one deviation), the candidate index (own, ±radius px in x and "
                      "y) whose frame has the largest least-quadrant |Laplacian| over 5×5 "
                      "quadrants at the pixel"
                    : "where the index spans > range frames within (2·radius+1)², the candidate "
                      "index (own, ±radius px in x and y) whose frame has the largest "
                      "least-quadrant |Laplacian| (3×3 quadrants) at the pixel; it replaces the "
                      "own index by more than z noise deviations, or by any amount where the "
                      "own frame's mean |Laplacian| over the window exceeds context × (its "
                      "measure + one deviation)"},
      {"passes", passes_asked},
      {"radius_px", params.radius},
      {"context", wide ? params.wide_context : params.local_context}};
}

// The candidates' positions in a (2·radius+1)² window: the centre and ±radius px in x and y.
cv::Mat candidate_cross(int radius) {
  const int w = 2 * radius + 1;
  cv::Mat cross(w, w, CV_8U, cv::Scalar(0));
  for (const cv::Point at : {cv::Point(radius, radius), cv::Point(0, radius), cv::Point(w - 1, radius),
                             cv::Point(radius, 0), cv::Point(radius, w - 1)})
    cross.at<unsigned char>(at) = 1;
  return cross;
}

}  // namespace

EdgeRefineResult refine_local_edges(const std::vector<cv::Mat>& frames, const cv::Mat& index,
                                    const EdgeRefineParams& params, double noise_sigma, bool wide) {
  StageTimer timer;
  const int passes_asked = wide ? params.wide_passes : params.local_passes;
  check_local_params(params);
  check_inputs(frames, index);

  EdgeRefineResult out;
  out.index = index.clone();
  out.report.name = wide ? "edge_local_wide" : "edge_local";
  out.report.model = local_edges_model(params, wide, passes_asked);
  if (!wide) out.report.model["z"] = params.local_z;
  if (passes_asked == 0 || params.radius == 0) {
    out.report.model["off"] = true;
    out.report.ms = timer.elapsed_ms();
    return out;
  }
  const LocalMeasure measure{params.radius, wide};
  const float deviation =
      noise_sigma > 0.0 ? static_cast<float>(noise_measure_std(measure, noise_sigma)) : 0.0f;
  const float margin = wide ? 0.0f : static_cast<float>(params.local_z * std::sqrt(2.0)) * deviation;
  const float context = static_cast<float>(wide ? params.wide_context : params.local_context);
  out.report.model["measure_deviation"] = deviation;
  // A window dominated by a stronger structure than the pixel's own chose the own index: the
  // pixel's own measure decides, with no margin. The wide quadrants decide only there.
  const auto decide = [&](const Undecided& p) {
    const bool borrowed = p.own_context > context * (p.own_measure + deviation);
    if (wide && !borrowed) return kKeep;
    return p.best_measure - p.own_measure > (borrowed ? 0.0f : margin) ? p.chosen : kKeep;
  };
  // Each pass moves the edge by up to radius px; the zone follows it. A later pass looks again only
  // where the last one can have changed the answer: pixels whose own index or a candidate (±radius
  // in x or y) moved, and pixels new to the zone. Elsewhere the same inputs would give the same
  // choice.
  long changed_total = 0, zone_first = 0;
  int passes = 0;
  cv::Mat zone_mask, previous_zone, q, lo, hi, current, moved, recheck;
  const cv::Mat cross = candidate_cross(params.radius);
  while (passes < passes_asked) {
    out.index.copyTo(current);  // candidates are read from the pass's input (its buffer is reused)
    edge_zone_mask(current, params.radius, params.min_range, zone_mask, q, lo, hi);
    if (passes > 0) recheck |= zone_mask & ~previous_zone;
    const auto [zone, changed] = choose_sharpest(
        frames, measure, out.index,
        edge_zone(current, zone_mask, params.radius, passes == 0 ? nullptr : &recheck), decide);
    if (passes == 0) zone_first = zone;
    ++passes;
    changed_total += changed;
    if (changed == 0) break;
    cv::compare(current, out.index, moved, cv::CMP_NE);
    moved &= current == current;  // NaN compares unequal to itself but never moves
    cv::dilate(moved, recheck, cross);
    zone_mask.copyTo(previous_zone);
  }
  const double total = static_cast<double>(index.total());
  out.report.metrics["passes_run"] = passes;
  out.report.metrics["edge_fraction"] = static_cast<double>(zone_first) / total;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed_total) / total;
  out.report.ms = timer.elapsed_ms();
  return out;
}

double dog_noise_measure_std(double noise_sigma, double sigma) {
  if (!(sigma > 0.0)) throw PipelineError("sigma", "the measure's Gaussian window must be > 0 px");
  return noise_measure_std(DogMeasure{sigma}, noise_sigma);
}

EdgeRefineResult refine_filled(const std::vector<cv::Mat>& frames, const cv::Mat& filled,
                               const cv::Mat& reliable, double sigma, double noise_sigma, double min_z) {
  StageTimer timer;
  if (!(sigma >= 0.0)) throw PipelineError("params.fill_refine", "fill_refine must be ≥ 0 px (0 = off)");
  check_inputs(frames, filled);
  if (reliable.type() != CV_32FC1 || reliable.size() != filled.size())
    throw PipelineError("reliable", "the reliable index must be CV_32F of the filled map's size");
  EdgeRefineResult out;
  out.index = filled.clone();
  out.report.name = "fill_refine";
  out.report.model = {
      {"rule",
       "each filled pixel takes, of its fill value and the nearest reliable index left, right, above "
       "and below, the one whose frame has the largest |DoG| measure at the pixel"},
      {"sigma_px", sigma}};
  if (sigma == 0.0) {
    out.report.model["off"] = true;
    out.report.ms = timer.elapsed_ms();
    return out;
  }
  // On a textureless patch every frame's measure is noise: another candidate wins only by more
  // than `min_z` standard deviations of the difference of two noise measures.
  const double margin =
      noise_sigma > 0.0 ? min_z * std::sqrt(2.0) * dog_noise_measure_std(noise_sigma, sigma) : 0.0;
  out.report.model["measure_margin"] = margin;
  const int rows = filled.rows, cols = filled.cols;
  // The nearest reliable index above and below each pixel (column scans); left and right come from
  // row scans in the gather.
  const float nan = std::numeric_limits<float>::quiet_NaN();
  cv::Mat above(filled.size(), CV_32F, cv::Scalar(nan)), below(filled.size(), CV_32F, cv::Scalar(nan));
  for (int y = 1; y < rows; ++y) {
    const float* r = reliable.ptr<float>(y - 1);
    const float* prev = above.ptr<float>(y - 1);
    float* a = above.ptr<float>(y);
    for (int x = 0; x < cols; ++x) a[x] = std::isnan(r[x]) ? prev[x] : r[x];
  }
  for (int y = rows - 2; y >= 0; --y) {
    const float* r = reliable.ptr<float>(y + 1);
    const float* next = below.ptr<float>(y + 1);
    float* b = below.ptr<float>(y);
    for (int x = 0; x < cols; ++x) b[x] = std::isnan(r[x]) ? next[x] : r[x];
  }
  const auto [holes, changed] = choose_sharpest(
      frames, DogMeasure{sigma}, out.index,
      [&](int y, std::vector<Undecided>& row) {
        const float* r = reliable.ptr<float>(y);
        const float* f = filled.ptr<float>(y);
        const float* a = above.ptr<float>(y);
        const float* b = below.ptr<float>(y);
        std::vector<float> right(static_cast<std::size_t>(cols), nan);
        for (int x = cols - 2; x >= 0; --x)
          right[static_cast<std::size_t>(x)] =
              std::isnan(r[x + 1]) ? right[static_cast<std::size_t>(x + 1)] : r[x + 1];
        float left = nan;
        for (int x = 0; x < cols; ++x) {
          if (std::isnan(r[x]) && !std::isnan(f[x])) {
            Undecided p;
            p.x = x;
            p.value = {f[x], left, right[static_cast<std::size_t>(x)], a[x], b[x]};
            row.push_back(p);
          }
          if (!std::isnan(r[x])) left = r[x];
        }
      },
      [margin = static_cast<float>(margin)](const Undecided& p) {
        return p.best_measure - p.own_measure > margin ? p.chosen : kKeep;
      });
  const double total = static_cast<double>(rows) * cols;
  out.report.metrics["filled_fraction"] = static_cast<double>(holes) / total;
  out.report.metrics["changed_fraction"] = static_cast<double>(changed) / total;
  out.report.ms = timer.elapsed_ms();
  return out;
}

EdgeRefineResult median_index(const cv::Mat& index, int ksize) {
  StageTimer timer;
  if (ksize < 1 || ksize % 2 == 0)
    throw PipelineError("params.index_median", "index_median must be odd and ≥ 1 (1 = off)");
  if (index.type() != CV_32FC1) throw PipelineError("index", "the index median needs a CV_32F index map");
  EdgeRefineResult out;
  out.report.name = "index_median";
  out.report.model = {{"ksize_px", ksize}};
  const cv::Mat finite = index == index;
  double lo = 0.0, hi = 0.0;
  if (ksize == 1 || cv::countNonZero(finite) == 0) {
    out.index = index.clone();
    out.report.model["off"] = true;
    out.report.ms = timer.elapsed_ms();
    return out;
  }
  cv::minMaxLoc(index, &lo, &hi, nullptr, nullptr, finite);
  const double step = hi > lo ? (hi - lo) / 255.0 : 1.0;
  cv::Mat q(index.size(), CV_8U, cv::Scalar(0));
  cv::Mat shifted;
  index.convertTo(shifted, CV_32F, 1.0, -lo);
  shifted.convertTo(q, CV_8U, 1.0 / step);  // saturating and rounding; NaN pixels are set below
  q.setTo(0, ~finite);
  out.index.create(index.size(), CV_32F);
  std::atomic<long> changed{0};
  // In stripes of rows on the cores, each read with ksize/2 rows beyond its own: a median takes no
  // rounding, so every kept row is the whole image's.
  detail::for_each_stripe(index.rows, ksize / 2, [&](const detail::Stripe& st) {
    cv::Mat m8;
    cv::medianBlur(q.rowRange(st.read_begin, st.read_end), m8, ksize);
    long n = 0;
    for (int y = st.begin; y < st.end; ++y) {
      const float* e = index.ptr<float>(y);
      const std::uint8_t* m = m8.ptr<std::uint8_t>(y - st.read_begin);
      float* o = out.index.ptr<float>(y);
      for (int x = 0; x < index.cols; ++x) {
        const float median = static_cast<float>(lo + m[x] * step);
        if (std::isnan(e[x]) || std::abs(e[x] - median) <= step) {
          o[x] = e[x];
        } else {
          o[x] = median;
          ++n;
        }
      }
    }
    changed += n;
  });
  out.report.model["quantum_frames"] = step;
  out.report.metrics["changed_fraction"] =
      static_cast<double>(changed.load()) / static_cast<double>(index.total());
  out.report.ms = timer.elapsed_ms();
  return out;
}

void scale_confidence_by_index_spread(cv::Mat& confidence, const cv::Mat& index, int ksize, double spread) {
  scale_confidence_by_spread(confidence, index, ksize, spread, "params.confidence_spread");
}

}  // namespace psfcam::pipeline::sweep
