#include "psfcam/pipeline/sweep/dog_baseline.hpp"

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <limits>

namespace psfcam::pipeline::sweep {

cv::Mat dog_focus_measure(const cv::Mat& frame, const DogParams& params) {
  cv::Mat fine, coarse, out;
  cv::GaussianBlur(frame, fine, cv::Size(), params.sigma_fine_px, 0, cv::BORDER_REFLECT);
  cv::GaussianBlur(frame, coarse, cv::Size(), params.sigma_coarse_px, 0, cv::BORDER_REFLECT);
  cv::absdiff(fine, coarse, fine);
  cv::GaussianBlur(fine, out, cv::Size(), params.aggregate_sigma_px, 0, cv::BORDER_REFLECT);
  return out;
}

DogResult dog_index_map(const std::vector<cv::Mat>& frames, const DogParams& params) {
  StageTimer timer;
  if (frames.empty()) throw PipelineError("frames", "dog baseline: empty stack");
  if (!(params.sigma_fine_px > 0.0) || !(params.sigma_coarse_px > params.sigma_fine_px))
    throw PipelineError("params.dog_sigma_coarse", "the DoG needs 0 < sigma_fine < sigma_coarse");
  if (!(params.aggregate_sigma_px > 0.0))
    throw PipelineError("params.dog_aggregate_sigma", "dog_aggregate_sigma must be > 0");
  if (params.median_px < 1 || params.median_px % 2 == 0)
    throw PipelineError("params.dog_median", "dog_median must be odd and ≥ 1");
  const cv::Size size = frames.front().size();
  const int n = static_cast<int>(frames.size());
  const float inf = std::numeric_limits<float>::infinity();
  // Run as a cost (−focus measure) so the neighbour bookkeeping matches the index-map stage.
  ScaleIndexMap scale;
  scale.best_frame.create(size, CV_32S);
  scale.cost_best.create(size, CV_32F);
  scale.cost_before.create(size, CV_32F);
  scale.cost_after.create(size, CV_32F);
  scale.cost_mean.create(size, CV_32F);
  const int halo = static_cast<int>(std::ceil(4.0 * (params.sigma_coarse_px + params.aggregate_sigma_px))) + 1;
  detail::for_each_stripe(size.height, halo, [&](const detail::Stripe& st) {
    const cv::Range read(st.read_begin, st.read_end);
    const int off = st.begin - st.read_begin;
    const int rows = st.end - st.begin, cols = size.width;
    cv::Mat prev(rows, cols, CV_32F), sum(rows, cols, CV_32F, cv::Scalar(0));
    cv::Mat idx_m = scale.best_frame.rowRange(st.begin, st.end);
    cv::Mat b_m = scale.cost_best.rowRange(st.begin, st.end);
    cv::Mat bb_m = scale.cost_before.rowRange(st.begin, st.end);
    cv::Mat ba_m = scale.cost_after.rowRange(st.begin, st.end);
    b_m.setTo(inf);
    bb_m.setTo(inf);
    ba_m.setTo(inf);
    idx_m.setTo(0);
    for (int i = 0; i < n; ++i) {
      const cv::Mat fm = dog_focus_measure(frames[static_cast<std::size_t>(i)].rowRange(read), params);
      for (int y = 0; y < rows; ++y) {
        const float* s = fm.ptr<float>(y + off);
        float* p = prev.ptr<float>(y);
        float* acc = sum.ptr<float>(y);
        int* idx = idx_m.ptr<int>(y);
        float* b = b_m.ptr<float>(y);
        float* bb = bb_m.ptr<float>(y);
        float* ba = ba_m.ptr<float>(y);
        for (int x = 0; x < cols; ++x) {
          const float v = -s[x];
          if (v < b[x]) {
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
    sum.convertTo(scale.cost_mean.rowRange(st.begin, st.end), CV_32F, 1.0 / n);
  });

  DogResult out;
  cv::Mat raw = refine_subframe(scale);
  if (params.median_px > 1) {
    // cv::medianBlur takes 8-bit for windows above 5; 5 and below work on float directly.
    if (params.median_px <= 5) {
      cv::medianBlur(raw, out.index, params.median_px);
    } else {
      cv::Mat q;
      raw.convertTo(q, CV_16U, 256.0);
      cv::medianBlur(q, q, 5);
      q.convertTo(out.index, CV_32F, 1.0 / 256.0);
    }
  } else {
    out.index = raw;
  }
  out.all_in_focus.create(size, CV_32F);
  out.confidence.create(size, CV_32F);
  for (int y = 0; y < size.height; ++y) {
    const int* idx = scale.best_frame.ptr<int>(y);
    const float* b = scale.cost_best.ptr<float>(y);
    const float* m = scale.cost_mean.ptr<float>(y);
    float* a = out.all_in_focus.ptr<float>(y);
    float* c = out.confidence.ptr<float>(y);
    for (int x = 0; x < size.width; ++x) {
      a[x] = frames[static_cast<std::size_t>(idx[x])].at<float>(y, x);
      // costs are −FM: (best − mean)/best of the focus measure.
      c[x] = b[x] < 0.0f ? std::clamp((m[x] - b[x]) / -b[x], 0.0f, 1.0f) : 0.0f;
    }
  }
  out.report.stage = "dog_baseline";
  out.report.model["focus_measure"] = "|DoG| aggregated by a Gaussian window";
  out.report.model["sigma_fine_px"] = params.sigma_fine_px;
  out.report.model["sigma_coarse_px"] = params.sigma_coarse_px;
  out.report.model["aggregate_sigma_px"] = params.aggregate_sigma_px;
  out.report.model["median_px"] = params.median_px;
  out.report.model["smoothing"] = "median filter of the index map (in place of the thesis's graph cut)";
  out.report.time_ms = timer.elapsed_ms();
  return out;
}

}  // namespace psfcam::pipeline::sweep
