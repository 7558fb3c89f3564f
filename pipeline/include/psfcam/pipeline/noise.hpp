#pragma once
// Sensor noise measured from an image itself, for every mode.

#include <opencv2/core.hpp>

namespace psfcam::pipeline {

// Noise σ of a grey CV_32F image by Immerkær's estimator: the mean |response| to the 3×3 mask
// [1 −2 1; −2 4 −2; 1 −2 1], which cancels locally planar signal, × √(π/2) / 6, in the image's
// units. Texture leaks into it, so it is an upper bound on textured images. Above 256 rows it
// reads 16 rows in every 64. A PipelineError("frames") for another type.
double measured_noise_sigma(const cv::Mat& image);

}  // namespace psfcam::pipeline
