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

namespace {

// The per-(seed, frame, 16-row block) stream every draw of a frame comes from.
std::uint64_t block_stream(const ExposureSettings& st, int blk) {
  return mix(mix(st.seed) ^ mix(st.frame_index * 0x632be59bd9b4e019ULL + static_cast<std::uint64_t>(blk)));
}

// Standard normal draws are kept as z·kNormalScale in int16 (±7.99σ; the error, 1.2e-4σ, is far
// below a DN), so that a field drawn ahead of time and one drawn while exposing are the same.
constexpr float kNormalScale = 4096.0f;

void draw_normal_row(cv::RNG& rng, std::vector<float>& scratch, std::int16_t* dst, int cols) {
  cv::Mat row(1, cols, CV_32F, scratch.data());
  rng.fill(row, cv::RNG::NORMAL, 0.0, 1.0);
  const float* __restrict src = scratch.data();
  std::int16_t* __restrict out = dst;
  for (int x = 0; x < cols; ++x) {
    // round half up via a positive truncation (vectorises without SSE4.1's roundps)
    const float v = std::clamp(src[x] * kNormalScale, -32767.0f, 32767.0f);
    out[x] = static_cast<std::int16_t>(static_cast<int>(v + 32768.5f) - 32768);
  }
}

}  // namespace

cv::Mat normal_field(cv::Size size, const ExposureSettings& st) {
  cv::Mat z(size, CV_16SC1);
  const int blocks = (size.height + kRowsPerBlock - 1) / kRowsPerBlock;
  cv::parallel_for_(cv::Range(0, blocks), [&](const cv::Range& range) {
    std::vector<float> scratch(static_cast<std::size_t>(size.width));
    for (int blk = range.start; blk < range.end; ++blk) {
      cv::RNG rng(block_stream(st, blk));
      const int y1 = std::min(size.height, (blk + 1) * kRowsPerBlock);
      for (int y = blk * kRowsPerBlock; y < y1; ++y) draw_normal_row(rng, scratch, z.ptr<std::int16_t>(y), size.width);
    }
  });
  return z;
}

cv::Mat expose(const cv::Mat& signal, const SensorModel& sensor, const ExposureSettings& st) {
  return expose_blend(signal, cv::Mat(), 0.0, sensor, st);
}

cv::Mat expose_blend(const cv::Mat& signal, const cv::Mat& other, double w, const SensorModel& sensor,
                     const ExposureSettings& st, const cv::Mat& normals) {
  CV_Assert(signal.type() == CV_32FC1);
  const bool blend = !other.empty();
  CV_Assert(!blend || (other.type() == CV_32FC1 && other.size() == signal.size()));
  const bool drawn = !normals.empty();
  CV_Assert(!drawn || (normals.type() == CV_16SC1 && normals.size() == signal.size()));
  const float wa = static_cast<float>(1.0 - w), wb = static_cast<float>(w);
  cv::Mat out(signal.size(), CV_16UC1);
  const float g = static_cast<float>(sensor.dn_per_electron(st.gain_db));
  const float e_scale = static_cast<float>(st.electrons_per_us * st.exposure_us);
  const float max_dn = static_cast<float>(sensor.max_dn());
  const float full_well = static_cast<float>(sensor.full_well_e);
  const float read = static_cast<float>(sensor.read_noise_e);
  const float read2 = read * read;
  const float black = static_cast<float>(sensor.black_level_dn);
  const float sigma_dn = st.model == NoiseModel::calibrated
                             ? static_cast<float>((st.sigma >= 0 ? st.sigma : sensor.calibrated_sigma(st.gain_db)) * sensor.max_dn())
                             : 0.0f;
  const bool noisy = st.model != NoiseModel::none;
  const bool physical = st.model == NoiseModel::physical;
  const int cols = signal.cols;
  const int blocks = (signal.rows + kRowsPerBlock - 1) / kRowsPerBlock;
  cv::parallel_for_(cv::Range(0, blocks), [&](const cv::Range& range) {
    std::vector<float> scratch(static_cast<std::size_t>(cols));
    std::vector<std::int16_t> zq(static_cast<std::size_t>(cols), 0);
    std::vector<float> z(static_cast<std::size_t>(cols), 0.0f);
    std::vector<float> lam(static_cast<std::size_t>(cols));
    for (int blk = range.start; blk < range.end; ++blk) {
      const std::uint64_t stream = block_stream(st, blk);
      cv::RNG rng(stream);
      std::mt19937_64 poisson_rng(stream);
      const int y1 = std::min(signal.rows, (blk + 1) * kRowsPerBlock);
      for (int y = blk * kRowsPerBlock; y < y1; ++y) {
        const float* s = signal.ptr<float>(y);
        const float* t = blend ? other.ptr<float>(y) : nullptr;
        std::uint16_t* o = out.ptr<std::uint16_t>(y);
        if (noisy) {
          const std::int16_t* q = zq.data();
          if (drawn) q = normals.ptr<std::int16_t>(y);
          else draw_normal_row(rng, scratch, zq.data(), cols);
          const std::int16_t* __restrict qq = q;
          float* __restrict zo = z.data();
          for (int x = 0; x < cols; ++x) zo[x] = static_cast<float>(qq[x]) * (1.0f / kNormalScale);
        }
        // Branch-free pass (vectorised): the normal approximation everywhere, rounded half up.
        float* __restrict lm = lam.data();
        const float* __restrict zz = z.data();
        const float* __restrict sa = s;
        std::uint16_t* __restrict oo = o;
        if (blend) {
          const float* __restrict tb = t;
          for (int x = 0; x < cols; ++x) lm[x] = std::max(0.0f, (wa * sa[x] + wb * tb[x]) * e_scale);
        } else {
          for (int x = 0; x < cols; ++x) lm[x] = std::max(0.0f, sa[x] * e_scale);
        }
        if (physical) {
          // Poisson(λ) + N(0, read²) ≈ N(λ, λ + read²); the full well clips the photo-charge.
          for (int x = 0; x < cols; ++x) {
            const float electrons = std::min(lm[x] + std::sqrt(lm[x] + read2) * zz[x], full_well + read * zz[x]);
            oo[x] = static_cast<std::uint16_t>(static_cast<int>(std::clamp(electrons * g + black, 0.0f, max_dn) + 0.5f));
          }
        } else {
          for (int x = 0; x < cols; ++x) {
            const float dn = std::min(lm[x], full_well) * g + black + sigma_dn * zz[x];
            oo[x] = static_cast<std::uint16_t>(static_cast<int>(std::clamp(dn, 0.0f, max_dn) + 0.5f));
          }
        }
        if (!physical) continue;
        // Exact Poisson where the normal approximation is poor (λ < 30 e-); the read noise is separate.
        for (int x = 0; x < cols; ++x) {
          if (!(lm[x] < 30.0f)) continue;
          std::poisson_distribution<int> pd(lm[x]);
          const float electrons = std::min(static_cast<float>(pd(poisson_rng)), full_well) + read * zz[x];
          o[x] = static_cast<std::uint16_t>(static_cast<int>(std::clamp(electrons * g + black, 0.0f, max_dn) + 0.5f));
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
