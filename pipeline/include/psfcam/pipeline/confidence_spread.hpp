#pragma once
// The locally-flat window's check, for every mode whose cost is summed over a window as if one
// value held across it (the sweep's index, the coded pair's blur).

#include <opencv2/core.hpp>
#include <string>

namespace psfcam::pipeline {

// Multiplies `confidence` (CV_32F, in place) by exp(−(s/spread)²), s the standard deviation of
// `value` over the ksize×ksize window (NaN left out; reflected at the borders). Near a depth edge
// or where the value is unstable the window holds several depths and no single value there is
// sure; on a surface s is the value's own noise. Throws PipelineError(spread_field) for spread ≤ 0,
// PipelineError("ksize") for an even or non-positive ksize and PipelineError("confidence") for maps
// of another type or size.
void scale_confidence_by_spread(cv::Mat& confidence, const cv::Mat& value, int ksize, double spread,
                                const std::string& spread_field);

}  // namespace psfcam::pipeline
