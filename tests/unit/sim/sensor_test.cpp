#include "psfcam/sim/sensor.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "sim_test_util.hpp"

namespace psfcam::sim {
namespace {

struct FlatFieldStats {
  double mean_dn, var_dn;
};

FlatFieldStats flat_field(const SensorModel& sensor, const ExposureSettings& e, double level) {
  const cv::Mat signal(256, 256, CV_32F, cv::Scalar(level));
  cv::Mat dn;
  expose(signal, sensor, e).convertTo(dn, CV_64F);
  cv::Scalar m, sd;
  cv::meanStdDev(dn, m, sd);
  return {m[0], sd[0] * sd[0]};
}

// Photon transfer: mean = g·λ, variance = g²·(λ + read²) + 1/12 (quantisation). With 65 536
// pixels the sample variance has a relative std of √(2/N) ≈ 0.6 %, so 3 % is > 5σ; the mean's
// std is √var/256 DN.
TEST(PhotonTransfer, FlatFieldMeanAndVarianceMatchTheSensorModel) {
  const SensorModel sensor = sensor_model_from_json(testing::rig("sim-voicecoil"));
  for (double gain_db : {0.0, 12.0}) {
    ExposureSettings e;
    e.exposure_us = 4000;
    e.gain_db = gain_db;
    e.electrons_per_us = 1.0;
    e.seed = 5;
    const double level = 0.5;
    const double lambda = level * e.electrons_per_us * e.exposure_us;  // 2000 e-
    const double g = sensor.dn_per_electron(gain_db);
    const auto s = flat_field(sensor, e, level);
    const double var = g * g * (lambda + sensor.read_noise_e * sensor.read_noise_e) + 1.0 / 12.0;
    EXPECT_NEAR(s.mean_dn, g * lambda, 4.0 * std::sqrt(var) / 256.0 + 0.01) << "gain " << gain_db;
    EXPECT_NEAR(s.var_dn, var, 0.03 * var) << "gain " << gain_db;
  }
}

TEST(PhotonTransfer, LowLightUsesExactPoissonStatistics) {
  // λ = 8 e- (below the normal-approximation threshold), high gain so each electron is many DN.
  SensorModel sensor = sensor_model_from_json(testing::rig("sim-voicecoil"));
  sensor.read_noise_e = 0.0;
  ExposureSettings e;
  e.exposure_us = 8;
  e.electrons_per_us = 1.0;
  e.gain_db = 24;
  e.seed = 2;
  const double g = sensor.dn_per_electron(e.gain_db);
  const auto s = flat_field(sensor, e, 1.0);
  EXPECT_NEAR(s.mean_dn, g * 8.0, 0.03 * g * 8.0);
  EXPECT_NEAR(s.var_dn, g * g * 8.0 + 1.0 / 12.0, 0.04 * g * g * 8.0);
}

TEST(PhotonTransfer, SaturatesAtFullWellAndAdcRange) {
  const SensorModel sensor = sensor_model_from_json(testing::rig("sim-voicecoil"));
  ExposureSettings e;
  e.exposure_us = 10000;
  e.electrons_per_us = sensor.full_well_e / 1000.0;  // 10× the full well
  const auto s = flat_field(sensor, e, 1.0);
  EXPECT_GT(s.mean_dn, sensor.max_dn() - 2.0);
  EXPECT_LE(s.mean_dn, sensor.max_dn());
}

TEST(SensorNoise, IsDeterministicPerSeedAndFrame) {
  const SensorModel sensor = sensor_model_from_json(testing::rig("sim-lcos"));
  const cv::Mat signal(64, 64, CV_32F, cv::Scalar(0.3));
  ExposureSettings e;
  e.seed = 11;
  e.frame_index = 3;
  const cv::Mat a = expose(signal, sensor, e), b = expose(signal, sensor, e);
  EXPECT_EQ(cv::norm(a, b, cv::NORM_INF), 0.0);
  e.frame_index = 4;
  EXPECT_GT(cv::norm(a, expose(signal, sensor, e), cv::NORM_L1), 0.0);
}

// The mock camera's live frames blend two noise-free images while exposing; the frame must be the
// one exposing the blended image would give, with the same noise.
TEST(SensorNoise, ExposingABlendIsExposingTheBlendedSignal) {
  const SensorModel sensor = sensor_model_from_json(testing::rig("sim-lcos"));
  cv::Mat a(48, 80, CV_32F), b(48, 80, CV_32F);
  cv::randu(a, 0.0, 1.0);
  cv::randu(b, 0.0, 1.0);
  ExposureSettings e;
  e.seed = 5;
  e.frame_index = 7;
  const double w = 0.3;
  cv::Mat mixed(a.size(), CV_32F);
  for (int y = 0; y < a.rows; ++y)  // the same float arithmetic as the blend
    for (int x = 0; x < a.cols; ++x)
      mixed.at<float>(y, x) = 0.7f * a.at<float>(y, x) + 0.3f * b.at<float>(y, x);
  const cv::Mat blended = expose_blend(a, b, w, sensor, e);
  EXPECT_EQ(cv::norm(blended, expose(mixed, sensor, e), cv::NORM_INF), 0.0);
  EXPECT_GT(cv::norm(blended, expose(a, sensor, e), cv::NORM_L1), 0.0);
  EXPECT_THROW(expose_blend(a, b(cv::Rect(0, 0, 40, 48)), w, sensor, e), cv::Exception);
}

// The deviates come by inversion from a table of 65 536 normal quantiles. Over 2^21 draws the
// sample mean has a std of 0.0007, the variance 0.001, the kurtosis 0.0034 and the 2σ tail
// fraction 0.00014; the bounds are 5–7 of those. The table's tails stop at ±4.3σ, which lowers the
// kurtosis by about 0.007 — inside the bound.
TEST(SensorNoise, NormalDeviatesHaveTheMomentsAndTailsOfAStandardNormal) {
  const std::vector<float> z = normal_deviates(12345, 1 << 21);
  double m1 = 0, m2 = 0, m4 = 0;
  int beyond2 = 0;
  for (float v : z) {
    m1 += v;
    m2 += static_cast<double>(v) * v;
    m4 += static_cast<double>(v) * v * v * v;
    beyond2 += std::abs(v) > 2.0f;
  }
  const double n = static_cast<double>(z.size());
  m1 /= n;
  m2 /= n;
  m4 /= n;
  EXPECT_NEAR(m1, 0.0, 0.004);
  EXPECT_NEAR(m2, 1.0, 0.005);
  EXPECT_NEAR(m4 / (m2 * m2), 3.0, 0.02);
  EXPECT_NEAR(beyond2 / n, 0.0455003, 0.001);
  const std::vector<float> other = normal_deviates(12346, 1 << 10);
  double dot = 0;
  for (std::size_t i = 0; i < other.size(); ++i) dot += static_cast<double>(other[i]) * z[i];
  EXPECT_LT(std::abs(dot / other.size()), 0.15);  // another stream is uncorrelated (5σ of 1/32)
}

TEST(SensorNoise, CalibratedModelUsesTheRigTableSigma) {
  auto rig = testing::rig("sim-lcos");
  rig["sensor"]["noise_calibration"] = nlohmann::json::parse(
      R"([{"gain_db": 0, "sigma": 0.001}, {"gain_db": 6, "sigma": 0.002}, {"gain_db": 12, "sigma": 0.005}])");
  const SensorModel sensor = sensor_model_from_json(rig);
  EXPECT_NEAR(sensor.calibrated_sigma(12), 0.005, 1e-12);
  EXPECT_NEAR(sensor.calibrated_sigma(9), 0.0035, 1e-12);  // linear between 6 and 12 dB
  ExposureSettings e;
  e.model = NoiseModel::calibrated;
  e.gain_db = 12;
  e.electrons_per_us = 2.0;
  e.exposure_us = 1250;  // 2500 e-: about half the ADC range at 12 dB
  const auto s = flat_field(sensor, e, 1.0);
  const double sigma_dn = 0.005 * sensor.max_dn();
  EXPECT_NEAR(std::sqrt(s.var_dn), std::sqrt(sigma_dn * sigma_dn + 1.0 / 12.0), 0.03 * sigma_dn);
}

// The daemon picks the LCoS pattern from noise_calibration (the σ at a gain); the simulator adds
// noise from the physical sensor model. For the simulated rigs the two must agree, or the pattern
// is chosen for a σ the frames do not have: each table row is the model's σ at the stated
// reference level, a quarter of full scale (config/README.md), within 1 % (the table's rounding).
TEST(SensorNoise, SimulatedRigTablesAreTheSensorModelAtTheReferenceLevel) {
  for (const std::string name : {"sim-voicecoil", "sim-linear-lens", "sim-lcos"}) {
    const auto rig = testing::rig(name);
    const SensorModel sensor = sensor_model_from_json(rig);
    ASSERT_FALSE(rig["sensor"]["noise_calibration"].empty()) << name;
    for (const auto& row : rig["sensor"]["noise_calibration"]) {
      ExposureSettings e;
      e.model = NoiseModel::physical;
      e.gain_db = row["gain_db"].get<double>();
      const double model = expected_noise_sigma(sensor, e, 0.25);
      EXPECT_NEAR(row["sigma"].get<double>(), model, 0.01 * model) << name << " at " << e.gain_db << " dB";
    }
  }
}

}  // namespace
}  // namespace psfcam::sim
