#include "psfcam/pipeline/sweep/dog_baseline.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "parallel_stripes.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/edge_refine.hpp"
#include "psfcam/pipeline/sweep/refine.hpp"
#include "stripe_argmin.hpp"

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
  // Run as a cost (−focus measure) so the neighbour bookkeeping matches the index-map stage.
  ScaleIndexMap scale;
  scale.best_frame.create(size, CV_32S);
  scale.cost_best.create(size, CV_32F);
  scale.cost_before.create(size, CV_32F);
  scale.cost_after.create(size, CV_32F);
  scale.cost_mean.create(size, CV_32F);
  const int halo =
      static_cast<int>(std::ceil(4.0 * (params.sigma_coarse_px + params.aggregate_sigma_px))) + 1;
  detail::for_each_stripe(size.height, halo, [&](const detail::Stripe& st) {
    const cv::Range read(st.read_begin, st.read_end);
    const int off = st.begin - st.read_begin;
    detail::StripeArgmin argmin(scale, st, size.width, false);
    for (int i = 0; i < n; ++i) {
      const cv::Mat fm = dog_focus_measure(frames[static_cast<std::size_t>(i)].rowRange(read), params);
      argmin.add(i, fm, off, true);
    }
    argmin.finish(n);
  });

  DogResult out;
  cv::Mat raw = refine_subframe(scale);
  if (params.median_px > 1) {
    // cv::medianBlur works on float for windows up to 5; above, only on 8-bit (median_index).
    if (params.median_px <= 5)
      cv::medianBlur(raw, out.index, params.median_px);
    else
      out.index = median_index(raw, params.median_px).index;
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
  out.report.name = "dog_baseline";
  out.report.model["focus_measure"] = "|DoG| aggregated by a Gaussian window";
  out.report.model["sigma_fine_px"] = params.sigma_fine_px;
  out.report.model["sigma_coarse_px"] = params.sigma_coarse_px;
  out.report.model["aggregate_sigma_px"] = params.aggregate_sigma_px;
  out.report.model["median_px"] = params.median_px;
  out.report.model["smoothing"] = "median filter of the index map (in place of the thesis's graph cut)";
  out.report.ms = timer.elapsed_ms();
  return out;
}

}  // namespace psfcam::pipeline::sweep
