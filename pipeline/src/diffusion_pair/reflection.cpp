// Reflections off the diffuser surface (thesis §5.3.1): F2' = a·F2 + b, a and b shared by the
// colour channels.
#include <cmath>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::diffusion {

ReflectionModel estimate_reflection(const cv::Mat& clear, const cv::Mat& diffused, double known_b) {
  if (clear.empty() || clear.size() != diffused.size() || clear.type() != diffused.type()) {
    throw PipelineError("diffused", "clear and diffused images must have the same size and type");
  }
  if (clear.depth() != CV_32F || (clear.channels() != 1 && clear.channels() != 3)) {
    throw PipelineError("clear", "reflection fit needs CV_32F images with 1 or 3 channels");
  }
  // Diffusion keeps each channel's mean (kernel energy 1), so mean(F2'_c) = a·mean(F1_c) + b.
  const cv::Scalar m1 = cv::mean(clear);
  const cv::Scalar m2 = cv::mean(diffused);
  const int ch = clear.channels();
  ReflectionModel model;
  model.samples = ch;
  double mx = 0.0;
  double my = 0.0;
  for (int c = 0; c < ch; ++c) {
    mx += m1[c] / ch;
    my += m2[c] / ch;
  }
  if (std::isfinite(known_b)) {
    model.b = known_b;
    model.a = mx > 0.0 ? (my - known_b) / mx : 1.0;
    model.method = "mean_ratio_given_b";
    return model;
  }
  if (ch == 3) {
    double sxx = 0.0;
    double sxy = 0.0;
    for (int c = 0; c < ch; ++c) {
      sxx += (m1[c] - mx) * (m1[c] - mx);
      sxy += (m1[c] - mx) * (m2[c] - my);
    }
    // the three equations only separate a from b when the channel means differ (≥ 2 % spread)
    if (sxx / ch > std::pow(0.02 * std::max(mx, 1e-6), 2.0) && sxy / sxx > 0.05) {
      model.a = sxy / sxx;
      model.b = my - model.a * mx;
      model.method = "channel_means";
      return model;
    }
  }
  // one equation for two unknowns: take the veil as zero (the thesis's a·F + b with b from the
  // reflected light, negligible for a holographic diffuser with 92 % transmission)
  model.a = mx > 0.0 ? my / mx : 1.0;
  model.b = 0.0;
  model.method = "mean_ratio";
  return model;
}

cv::Mat remove_reflection(const cv::Mat& diffused, const ReflectionModel& model) {
  cv::Mat out;
  diffused.convertTo(out, CV_32F, 1.0 / model.a, -model.b / model.a);
  return out;
}

}  // namespace psfcam::pipeline::diffusion
