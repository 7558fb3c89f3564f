#pragma once
// The sensor: photons → electrons (Poisson) → read noise (Gaussian) → gain → quantisation, with
// full-well and ADC saturation. Deterministic for a (seed, frame_index) pair and independent of the
// number of threads (noise is drawn per block of rows from its own stream).

#include <cstdint>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/sim/rig_model.hpp"

namespace psfcam::sim {

enum class NoiseModel {
  physical,    // Poisson–Gaussian from the sensor model (default)
  calibrated,  // additive Gaussian with the rig's noise_calibration σ at the gain (or noise_sigma)
  none,        // quantisation only
};
NoiseModel noise_model_from_string(const std::string& name);
std::string to_string(NoiseModel model);

struct ExposureSettings {
  double exposure_us = 5000.0;
  double gain_db = 0.0;
  // Photo-electrons per µs collected from a white (radiance 1) surface through the open lens.
  double electrons_per_us = 2.0;
  NoiseModel model = NoiseModel::physical;
  double sigma = -1.0;  // calibrated model: σ (fraction of full scale); < 0 = from the rig table
  std::uint64_t seed = 0;
  std::uint64_t frame_index = 0;
};

// `signal` (CV_32F, relative radiance through the aperture: 1 = white, open lens) → CV_16UC1 DN.
cv::Mat expose(const cv::Mat& signal, const SensorModel& sensor, const ExposureSettings& settings);

// The same for the signal (1 − w)·a + w·b, blended row by row as it is exposed (one pass over
// memory instead of two: the mock camera's live frames between two prepared states).
cv::Mat expose_blend(const cv::Mat& a, const cv::Mat& b, double w, const SensorModel& sensor,
                     const ExposureSettings& settings);

// The simulator's standard normal deviates, as a test sees them: `count` draws of one stream.
std::vector<float> normal_deviates(std::uint64_t stream, int count);

// The noise std (fraction of full scale) expected for a mean signal level (fraction of full scale)
// under `settings` — what a pipeline should assume as σ.
double expected_noise_sigma(const SensorModel& sensor, const ExposureSettings& settings,
                            double level_fraction);

}  // namespace psfcam::sim
