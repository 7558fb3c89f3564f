#include "psfcam/pipeline/sweep/guided_filter.hpp"

#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::sweep {

namespace {

void box_mean(const cv::Mat& in, cv::Mat& out, cv::Size box) {
  cv::boxFilter(in, out, CV_32F, box, cv::Point(-1, -1), true, cv::BORDER_REFLECT);
}

}  // namespace

GreyGuidedFilter::GreyGuidedFilter(const cv::Mat& guide, int radius, double eps)
    : guide_(guide), box_(2 * radius + 1, 2 * radius + 1) {
  if (guide.type() != CV_32FC1) throw PipelineError("guide", "guided filter: the guide must be CV_32FC1");
  if (radius < 1) throw PipelineError("radius", "guided filter: radius must be ≥ 1");
  if (!(eps > 0.0)) throw PipelineError("eps", "guided filter: eps must be > 0");
  cv::Mat mean_sq;
  box_mean(guide, mean_guide_, box_);
  cv::sqrBoxFilter(guide, mean_sq, CV_32F, box_, cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  inv_var_.create(guide.size(), CV_32F);
  const float e = static_cast<float>(eps);
  for (int y = 0; y < guide.rows; ++y) {
    const float* m = mean_guide_.ptr<float>(y);
    const float* s = mean_sq.ptr<float>(y);
    float* iv = inv_var_.ptr<float>(y);
    for (int x = 0; x < guide.cols; ++x) iv[x] = 1.0f / (std::max(s[x] - m[x] * m[x], 0.0f) + e);
  }
}

void GreyGuidedFilter::filter(const cv::Mat& input, cv::Mat& out) {
  if (input.type() != CV_32FC1 || input.size() != guide_.size())
    throw PipelineError("input", "guided filter: the input must be CV_32FC1 of the guide's size");
  const int rows = input.rows, cols = input.cols;
  box_mean(input, mean_p_, box_);
  cv::multiply(guide_, input, a_);
  box_mean(a_, mean_ip_, box_);
  // a into a_, b into mean_p_ (each pixel's mean p is read before it is overwritten).
  for (int y = 0; y < rows; ++y) {
    const float* mi = mean_guide_.ptr<float>(y);
    const float* iv = inv_var_.ptr<float>(y);
    const float* mip = mean_ip_.ptr<float>(y);
    float* mp = mean_p_.ptr<float>(y);
    float* a = a_.ptr<float>(y);
    for (int x = 0; x < cols; ++x) {
      const float ax = (mip[x] - mi[x] * mp[x]) * iv[x];
      a[x] = ax;
      mp[x] -= ax * mi[x];
    }
  }
  box_mean(a_, mean_a_, box_);
  box_mean(mean_p_, mean_b_, box_);
  out.create(input.size(), CV_32F);
  for (int y = 0; y < rows; ++y) {
    const float* g = guide_.ptr<float>(y);
    const float* ma = mean_a_.ptr<float>(y);
    const float* mb = mean_b_.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < cols; ++x) o[x] = ma[x] * g[x] + mb[x];
  }
}

}  // namespace psfcam::pipeline::sweep
