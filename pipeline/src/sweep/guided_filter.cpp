#include "psfcam/pipeline/sweep/guided_filter.hpp"

#include <algorithm>

#include "psfcam/pipeline/box_filter.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {

GreyGuidedFilter::GreyGuidedFilter(const cv::Mat& guide, int radius, double eps)
    : guide_(guide), box_(2 * radius + 1, 2 * radius + 1) {
  if (guide.type() != CV_32FC1) throw PipelineError("guide", "guided filter: the guide must be CV_32FC1");
  if (radius < 1) throw PipelineError("radius", "guided filter: radius must be ≥ 1");
  if (!(eps > 0.0)) throw PipelineError("eps", "guided filter: eps must be > 0");
  mean_guide_.create(guide.size(), CV_32F);
  inv_var_.create(guide.size(), CV_32F);
  const float e = static_cast<float>(eps);
  box_means({{BoxTerm::Kind::value, &guide}, {BoxTerm::Kind::square, &guide}}, box_.width,
            [&](int y, int x0, int x1, const float* const* means) {
              const float* m = means[0];
              const float* s = means[1];
              float* mg = mean_guide_.ptr<float>(y) + x0;
              float* iv = inv_var_.ptr<float>(y) + x0;
              for (int x = 0; x < x1 - x0; ++x) {
                mg[x] = m[x];
                iv[x] = 1.0f / (std::max(s[x] - m[x] * m[x], 0.0f) + e);
              }
            });
}

void GreyGuidedFilter::filter(const cv::Mat& input, cv::Mat& out) {
  if (input.type() != CV_32FC1 || input.size() != guide_.size())
    throw PipelineError("input", "guided filter: the input must be CV_32FC1 of the guide's size");
  const int k = box_.width;
  a_.create(input.size(), CV_32F);
  b_.create(input.size(), CV_32F);
  // a = (mean(I·p) − mean(I)·mean(p)) / (var(I) + eps), b = mean(p) − a·mean(I).
  box_means({{BoxTerm::Kind::value, &input}, {BoxTerm::Kind::product, &guide_, &input}}, k,
            [&](int y, int x0, int x1, const float* const* means) {
              const float* mp = means[0];
              const float* mip = means[1];
              const float* mi = mean_guide_.ptr<float>(y) + x0;
              const float* iv = inv_var_.ptr<float>(y) + x0;
              float* a = a_.ptr<float>(y) + x0;
              float* b = b_.ptr<float>(y) + x0;
              for (int x = 0; x < x1 - x0; ++x) {
                const float ax = (mip[x] - mi[x] * mp[x]) * iv[x];
                a[x] = ax;
                b[x] = mp[x] - ax * mi[x];
              }
            });
  // q = mean(a)·I + mean(b); `out` may be `input`, which is no longer read.
  out.create(input.size(), CV_32F);
  box_means({{BoxTerm::Kind::value, &a_}, {BoxTerm::Kind::value, &b_}}, k,
            [&](int y, int x0, int x1, const float* const* means) {
              const float* ma = means[0];
              const float* mb = means[1];
              const float* g = guide_.ptr<float>(y) + x0;
              float* o = out.ptr<float>(y) + x0;
              for (int x = 0; x < x1 - x0; ++x) o[x] = ma[x] * g[x] + mb[x];
            });
}

}  // namespace psfcam::pipeline::sweep
