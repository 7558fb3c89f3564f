#include "psfcam/pipeline/sweep/index_map.hpp"

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <limits>

namespace psfcam::pipeline::sweep {

void high_pass(const cv::Mat& image, cv::Mat& out) {
  cv::Laplacian(image, out, CV_32F, 1, 1.0, 0.0, cv::BORDER_REFLECT);
}

ScaleIndexMap index_map_at_scale(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus, int r) {
  if (frames.empty()) throw PipelineError("frames", "index map: empty stack");
  if (r < 1) throw PipelineError("params.r", "r must be ≥ 1, got " + std::to_string(r));
  const cv::Size size = all_in_focus.size();
  const float inf = std::numeric_limits<float>::infinity();
  ScaleIndexMap out;
  out.best_frame.create(size, CV_32S);
  out.cost_best.create(size, CV_32F);
  out.cost_before.create(size, CV_32F);
  out.cost_after.create(size, CV_32F);
  out.cost_mean.create(size, CV_32F);
  const int n = static_cast<int>(frames.size());
  const int window = 2 * r + 1;

  detail::for_each_stripe(size.height, r, [&](const detail::Stripe& st) {
    const cv::Range read(st.read_begin, st.read_end);
    const int off = st.begin - st.read_begin;
    const int rows = st.end - st.begin, cols = size.width;
    // Filters on a row range of the full image read the real rows beyond it (no isolated border).
    cv::Mat hp_ref, hp, diff, cost, prev(rows, cols, CV_32F), sum(rows, cols, CV_32F, cv::Scalar(0));
    high_pass(all_in_focus.rowRange(read), hp_ref);
    cv::Mat best_frame = out.best_frame.rowRange(st.begin, st.end);
    cv::Mat cost_best = out.cost_best.rowRange(st.begin, st.end);
    cv::Mat cost_before = out.cost_before.rowRange(st.begin, st.end);
    cv::Mat cost_after = out.cost_after.rowRange(st.begin, st.end);
    cost_best.setTo(inf);
    cost_before.setTo(inf);
    cost_after.setTo(inf);
    best_frame.setTo(0);
    for (int i = 0; i < n; ++i) {
      high_pass(frames[static_cast<std::size_t>(i)].rowRange(read), hp);
      cv::absdiff(hp, hp_ref, diff);  // eq 6.16: |H(F_i) − H(I)|, then the local window
      cv::blur(diff, cost, cv::Size(window, window), cv::Point(-1, -1), cv::BORDER_REFLECT);
      for (int y = 0; y < rows; ++y) {
        const float* s = cost.ptr<float>(y + off);
        float* p = prev.ptr<float>(y);
        float* acc = sum.ptr<float>(y);
        int* idx = best_frame.ptr<int>(y);
        float* b = cost_best.ptr<float>(y);
        float* bb = cost_before.ptr<float>(y);
        float* ba = cost_after.ptr<float>(y);
        for (int x = 0; x < cols; ++x) {
          const float v = s[x];
          if (v < b[x]) {  // eq 6.15: running argmin over frames
            bb[x] = i > 0 ? p[x] : inf;
            b[x] = v;
            ba[x] = inf;
            idx[x] = i;
          } else if (idx[x] == i - 1) {
            ba[x] = v;
          }
          p[x] = v;
          acc[x] += v;
        }
      }
    }
    sum.convertTo(out.cost_mean.rowRange(st.begin, st.end), CV_32F, 1.0 / n);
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

cv::Mat merge_consistent(const std::vector<cv::Mat>& level_maps, double tau) {
  if (level_maps.empty()) throw PipelineError("levels", "merge: no index maps");
  const cv::Mat& base = level_maps.front();
  cv::Mat lo = base.clone(), hi = base.clone();
  for (std::size_t l = 1; l < level_maps.size(); ++l) {
    cv::min(lo, level_maps[l], lo);
    cv::max(hi, level_maps[l], hi);
  }
  // eq 6.17: keep M_0 where the levels agree to within τ.
  cv::Mat spread = hi - lo;
  cv::Mat out = base.clone();
  out.setTo(std::numeric_limits<float>::quiet_NaN(), spread >= tau);
  return out;
}

MultiScaleIndex multiscale_index_maps(const std::vector<cv::Mat>& frames, const cv::Mat& all_in_focus,
                                      const IndexMapParams& params) {
  StageTimer timer;
  if (params.k < 1) throw PipelineError("params.k", "k must be ≥ 1, got " + std::to_string(params.k));
  if (!(params.tau > 0.0))
    throw PipelineError("params.tau", "tau must be > 0, got " + std::to_string(params.tau));
  MultiScaleIndex out;
  out.report.stage = "index_maps";
  const cv::Size size = all_in_focus.size();
  out.levels_used = supported_levels(size, params.k, params.r);

  out.full = index_map_at_scale(frames, all_in_focus, params.r);
  out.full_index = refine_subframe(out.full);
  out.level_maps.push_back(out.full_index);

  std::vector<cv::Mat> level_frames;
  cv::Mat level_ref = all_in_focus;
  const std::vector<cv::Mat>* current = &frames;
  nlohmann::json level_sizes = nlohmann::json::array({{size.width, size.height}});
  for (int l = 1; l < out.levels_used; ++l) {
    std::vector<cv::Mat> next(current->size());
    cv::parallel_for_(cv::Range(0, static_cast<int>(next.size())), [&](const cv::Range& range) {
      for (int i = range.start; i < range.end; ++i)
        cv::pyrDown((*current)[static_cast<std::size_t>(i)], next[static_cast<std::size_t>(i)]);
    });
    level_frames = std::move(next);
    current = &level_frames;
    cv::pyrDown(level_ref, level_ref);
    const ScaleIndexMap scale = index_map_at_scale(level_frames, level_ref, params.r);
    cv::Mat up;
    // Nearest neighbour: the coarse index is not blended across a depth edge before the check.
    cv::resize(refine_subframe(scale), up, size, 0, 0, cv::INTER_NEAREST);
    out.level_maps.push_back(up);
    level_sizes.push_back({level_ref.cols, level_ref.rows});
  }
  out.reliable = merge_consistent(out.level_maps, params.tau);
  cv::Mat contrast = (out.full.cost_mean - out.full.cost_best) / out.full.cost_mean;
  out.reliable.setTo(std::numeric_limits<float>::quiet_NaN(), contrast < params.min_contrast);

  const double total = static_cast<double>(size.area());
  const double reliable = static_cast<double>(cv::countNonZero(out.reliable == out.reliable));
  out.report.model["levels_requested"] = params.k;
  out.report.model["levels_used"] = out.levels_used;
  out.report.model["levels_reason"] =
      "coarsest level keeps ≥ 4·(2r+1) = " + std::to_string(4 * (2 * params.r + 1)) +
      " px on the shorter side (its window spans at most a quarter of the image)";
  out.report.model["level_sizes"] = level_sizes;
  out.report.model["r"] = params.r;
  out.report.model["tau"] = params.tau;
  out.report.model["min_contrast"] = params.min_contrast;
  out.report.metrics["reliable_fraction"] = reliable / total;
  out.report.time_ms = timer.elapsed_ms();
  return out;
}

}  // namespace psfcam::pipeline::sweep
