#include "psfcam/sim/sensor.hpp"

#include <opencv2/core/utility.hpp>

#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

namespace psfcam::sim {
namespace {

constexpr int kRowsPerBlock = 16;

std::uint64_t mix(std::uint64_t x) {  // splitmix64 finaliser
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31);
}

}  // namespace

NoiseModel noise_model_from_string(const std::string& name) {
  if (name == "physical") return NoiseModel::physical;
  if (name == "calibrated") return NoiseModel::calibrated;
  if (name == "none") return NoiseModel::none;
  throw SimError("noise", "expected \"physical\", \"calibrated\" or \"none\", got \"" + name + "\"");
}

std::string to_string(NoiseModel m) {
  switch (m) {
    case NoiseModel::physical: return "physical";
    case NoiseModel::calibrated: return "calibrated";
    case NoiseModel::none: return "none";
  }
  return "physical";
}

cv::Mat expose(const cv::Mat& signal, const SensorModel& sensor, const ExposureSettings& st) {
  return expose_blend(signal, cv::Mat(), 0.0, sensor, st);
}

cv::Mat expose_blend(const cv::Mat& signal, const cv::Mat& other, double w, const SensorModel& sensor,
                     const ExposureSettings& st) {
  CV_Assert(signal.type() == CV_32FC1);
  const bool blend = !other.empty();
  CV_Assert(!blend || (other.type() == CV_32FC1 && other.size() == signal.size()));
  const float wa = static_cast<float>(1.0 - w), wb = static_cast<float>(w);
  cv::Mat out(signal.size(), CV_16UC1);
  const double g = sensor.dn_per_electron(st.gain_db);
  const double e_scale = st.electrons_per_us * st.exposure_us;
  const double max_dn = sensor.max_dn();
  const double sigma_dn = st.model == NoiseModel::calibrated
                              ? (st.sigma >= 0 ? st.sigma : sensor.calibrated_sigma(st.gain_db)) * max_dn
                              : 0.0;
  const int blocks = (signal.rows + kRowsPerBlock - 1) / kRowsPerBlock;
  cv::parallel_for_(cv::Range(0, blocks), [&](const cv::Range& range) {
    std::vector<float> z(static_cast<std::size_t>(signal.cols));
    std::vector<float> mixed(blend ? static_cast<std::size_t>(signal.cols) : 0);
    for (int blk = range.start; blk < range.end; ++blk) {
      const std::uint64_t stream = mix(mix(st.seed) ^ mix(st.frame_index * 0x632be59bd9b4e019ULL + static_cast<std::uint64_t>(blk)));
      cv::RNG rng(stream);
      std::mt19937_64 poisson_rng(stream);
      const int y1 = std::min(signal.rows, (blk + 1) * kRowsPerBlock);
      for (int y = blk * kRowsPerBlock; y < y1; ++y) {
        const float* s = signal.ptr<float>(y);
        if (blend) {
          const float* t = other.ptr<float>(y);
          for (int x = 0; x < signal.cols; ++x) mixed[static_cast<std::size_t>(x)] = wa * s[x] + wb * t[x];
          s = mixed.data();
        }
        std::uint16_t* o = out.ptr<std::uint16_t>(y);
        if (st.model != NoiseModel::none) {
          cv::Mat zrow(1, signal.cols, CV_32F, z.data());
          rng.fill(zrow, cv::RNG::NORMAL, 0.0, 1.0);
        }
        for (int x = 0; x < signal.cols; ++x) {
          const double lambda = std::max(0.0, static_cast<double>(s[x]) * e_scale);
          double dn;
          if (st.model == NoiseModel::physical) {
            double electrons;
            if (lambda < 30.0) {
              // Exact Poisson where the normal approximation is poor; the read noise is separate.
              std::poisson_distribution<int> pd(lambda);
              electrons = std::min<double>(pd(poisson_rng), sensor.full_well_e) + sensor.read_noise_e * z[static_cast<std::size_t>(x)];
            } else {
              // Poisson(λ) + N(0, read²) ≈ N(λ, λ + read²); the full well clips the photo-charge.
              electrons = lambda + std::sqrt(lambda + sensor.read_noise_e * sensor.read_noise_e) * z[static_cast<std::size_t>(x)];
              electrons = std::min(electrons, sensor.full_well_e + sensor.read_noise_e * z[static_cast<std::size_t>(x)]);
            }
            dn = electrons * g + sensor.black_level_dn;
          } else {
            dn = std::min(lambda, sensor.full_well_e) * g + sensor.black_level_dn;
            if (st.model == NoiseModel::calibrated) dn += sigma_dn * z[static_cast<std::size_t>(x)];
          }
          o[x] = static_cast<std::uint16_t>(std::clamp(std::nearbyint(dn), 0.0, max_dn));
        }
      }
    }
  });
  return out;
}

double expected_noise_sigma(const SensorModel& sensor, const ExposureSettings& st, double level_fraction) {
  const double max_dn = sensor.max_dn();
  switch (st.model) {
    case NoiseModel::none: return 1.0 / std::sqrt(12.0) / max_dn;
    case NoiseModel::calibrated: return st.sigma >= 0 ? st.sigma : sensor.calibrated_sigma(st.gain_db);
    case NoiseModel::physical: {
      const double g = sensor.dn_per_electron(st.gain_db);
      const double electrons = level_fraction * max_dn / g;
      const double var_dn = g * g * (electrons + sensor.read_noise_e * sensor.read_noise_e) + 1.0 / 12.0;
      return std::sqrt(var_dn) / max_dn;
    }
  }
  return 0.0;
}

}  // namespace psfcam::sim
