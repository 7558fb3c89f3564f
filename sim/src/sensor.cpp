#include "psfcam/sim/sensor.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <opencv2/core/utility.hpp>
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
    case NoiseModel::physical:
      return "physical";
    case NoiseModel::calibrated:
      return "calibrated";
    case NoiseModel::none:
      return "none";
  }
  return "physical";
}

namespace {

// The per-(seed, frame, 16-row block) stream every draw of a frame comes from.
std::uint64_t block_stream(const ExposureSettings& st, int blk) {
  return mix(mix(st.seed) ^ mix(st.frame_index * 0x632be59bd9b4e019ULL + static_cast<std::uint64_t>(blk)));
}

// Standard normal deviates by inversion: 16 random bits pick one of 65 536 equal-probability bins,
// each represented by the normal quantile at its centre, scaled so the table has unit variance
// (the bins' spread would otherwise lose 0.02 %). The tails stop at ±4.3σ (expected 20 pixels of
// a 1280×1024 frame beyond it). One 64-bit hash gives four deviates, several times faster than a
// ziggurat, and that is most of a simulated frame's cost at full size.
constexpr int kNormalBits = 16;

double inverse_normal_cdf(double p) {
  // Newton on Φ(x) = erfc(−x/√2)/2, safeguarded by bisection of a bracket that always holds the
  // root (a plain Newton step from a poor guess overshoots in the far tails).
  double lo = -40.0, hi = 40.0, x = 0.0;
  for (int i = 0; i < 200; ++i) {
    const double f = 0.5 * std::erfc(-x / std::numbers::sqrt2) - p;
    if (f < 0)
      lo = x;
    else
      hi = x;
    const double d = std::exp(-0.5 * x * x) / std::sqrt(2.0 * std::numbers::pi);
    double next = d > 0 ? x - f / d : 0.5 * (lo + hi);
    if (!(next > lo && next < hi)) next = 0.5 * (lo + hi);
    if (std::abs(next - x) < 1e-13) return next;
    x = next;
  }
  return x;
}

const std::vector<float>& normal_quantiles() {
  static const std::vector<float> table = [] {
    const int n = 1 << kNormalBits;
    std::vector<double> q(static_cast<std::size_t>(n));
    double sum2 = 0.0;
    for (int i = 0; i < n / 2; ++i) {  // symmetric: exact zero mean
      const double v = inverse_normal_cdf((i + 0.5) / n);
      q[static_cast<std::size_t>(i)] = v;
      q[static_cast<std::size_t>(n - 1 - i)] = -v;
      sum2 += 2.0 * v * v;
    }
    const double scale = 1.0 / std::sqrt(sum2 / n);
    std::vector<float> t(static_cast<std::size_t>(n));
    for (int i = 0; i < n; ++i)
      t[static_cast<std::size_t>(i)] = static_cast<float>(q[static_cast<std::size_t>(i)] * scale);
    return t;
  }();
  return table;
}

void draw_normal_row(std::uint64_t& state, float* dst, int cols) {
  const float* table = normal_quantiles().data();
  int x = 0;
  for (; x + 4 <= cols; x += 4) {
    state += 0x9e3779b97f4a7c15ULL;
    const std::uint64_t r = mix(state);
    dst[x] = table[r & 0xffff];
    dst[x + 1] = table[(r >> 16) & 0xffff];
    dst[x + 2] = table[(r >> 32) & 0xffff];
    dst[x + 3] = table[r >> 48];
  }
  if (x < cols) {
    state += 0x9e3779b97f4a7c15ULL;
    std::uint64_t r = mix(state);
    for (; x < cols; ++x, r >>= 16) dst[x] = table[r & 0xffff];
  }
}

}  // namespace

std::vector<float> normal_deviates(std::uint64_t stream, int count) {
  std::vector<float> z(static_cast<std::size_t>(std::max(0, count)));
  draw_normal_row(stream, z.data(), count);
  return z;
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
  const float g = static_cast<float>(sensor.dn_per_electron(st.gain_db));
  const float e_scale = static_cast<float>(st.electrons_per_us * st.exposure_us);
  const float max_dn = static_cast<float>(sensor.max_dn());
  const float full_well = static_cast<float>(sensor.full_well_e);
  const float read = static_cast<float>(sensor.read_noise_e);
  const float read2 = read * read;
  const float black = static_cast<float>(sensor.black_level_dn);
  const float sigma_dn =
      st.model == NoiseModel::calibrated
          ? static_cast<float>((st.sigma >= 0 ? st.sigma : sensor.calibrated_sigma(st.gain_db)) *
                               sensor.max_dn())
          : 0.0f;
  const bool noisy = st.model != NoiseModel::none;
  const bool physical = st.model == NoiseModel::physical;
  const int cols = signal.cols;
  const int blocks = (signal.rows + kRowsPerBlock - 1) / kRowsPerBlock;
  cv::parallel_for_(cv::Range(0, blocks), [&](const cv::Range& range) {
    std::vector<float> z(static_cast<std::size_t>(cols), 0.0f);
    std::vector<float> lam(static_cast<std::size_t>(cols));
    for (int blk = range.start; blk < range.end; ++blk) {
      const std::uint64_t stream = block_stream(st, blk);
      std::uint64_t normal_state = stream;
      std::mt19937_64 poisson_rng(stream);
      const int y1 = std::min(signal.rows, (blk + 1) * kRowsPerBlock);
      for (int y = blk * kRowsPerBlock; y < y1; ++y) {
        const float* s = signal.ptr<float>(y);
        const float* t = blend ? other.ptr<float>(y) : nullptr;
        std::uint16_t* o = out.ptr<std::uint16_t>(y);
        if (noisy) draw_normal_row(normal_state, z.data(), cols);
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
            const float electrons =
                std::min(lm[x] + std::sqrt(lm[x] + read2) * zz[x], full_well + read * zz[x]);
            oo[x] = static_cast<std::uint16_t>(
                static_cast<int>(std::clamp(electrons * g + black, 0.0f, max_dn) + 0.5f));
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
          o[x] = static_cast<std::uint16_t>(
              static_cast<int>(std::clamp(electrons * g + black, 0.0f, max_dn) + 0.5f));
        }
      }
    }
  });
  return out;
}

double expected_noise_sigma(const SensorModel& sensor, const ExposureSettings& st, double level_fraction) {
  const double max_dn = sensor.max_dn();
  switch (st.model) {
    case NoiseModel::none:
      return 1.0 / std::sqrt(12.0) / max_dn;
    case NoiseModel::calibrated:
      return st.sigma >= 0 ? st.sigma : sensor.calibrated_sigma(st.gain_db);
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
