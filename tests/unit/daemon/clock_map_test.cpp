// Mapping a camera clock to the host clock (ClockMap): offset and drift are fitted, not assumed.
#include "psfcam/daemon/sync/clock_map.hpp"

#include <gtest/gtest.h>

#include <random>

namespace psfcam::daemon::sync {
namespace {

// A camera clock 3.2 s behind the host's and 40 ppm fast, over a 2 s stack at 100 fps.
constexpr std::int64_t kHost0 = 5'000'000'000'000;  // host instants far from zero, as on a running board
constexpr double kOffsetNs = 3.2e9, kDrift = 40e-6;
std::int64_t camera_of(std::int64_t host) {
  return static_cast<std::int64_t>(static_cast<double>(host - kHost0) * (1 + kDrift)) + kHost0 -
         static_cast<std::int64_t>(kOffsetNs);
}

TEST(ClockMap, ExactPairsRecoverOffsetAndDriftWithTheJitterAsResidual) {
  ClockMap map(ClockMap::Kind::exact);
  std::mt19937 rng(3);
  std::normal_distribution<double> jitter(0.0, 2000.0);  // 2 us edge jitter
  for (int i = 0; i < 200; ++i) {
    const std::int64_t host = kHost0 + i * 10'000'000LL;
    map.add(camera_of(host), host + static_cast<std::int64_t>(jitter(rng)));
  }
  // Drift: 200 points over 2 s with 2 us noise give a slope error of about 2 us / 2 s / sqrt(50) ~ 0.15 ppm.
  EXPECT_NEAR(map.drift_ppm(), -kDrift / (1 + kDrift) * 1e6, 1.0);
  // Any instant inside the stack maps back within 3 us (1.5 sigma of the jitter, averaged).
  for (int i = 0; i < 200; i += 17) {
    const std::int64_t host = kHost0 + i * 10'000'000LL + 1234;
    EXPECT_NEAR(static_cast<double>(map.to_host(camera_of(host))), static_cast<double>(host), 3000.0);
  }
  EXPECT_NEAR(map.residual_us(), 2.0, 0.5);
  EXPECT_EQ(map.points(), 200u);
}

TEST(ClockMap, ArrivalsGiveTheLowerEnvelopeSoTheMappedInstantErrsLateByTheFastestTransfer) {
  ClockMap map(ClockMap::Kind::upper_bound);
  std::mt19937 rng(5);
  std::exponential_distribution<double> transfer(1.0 / 3e6);  // 3 ms mean beyond the 1 ms minimum
  for (int i = 0; i < 100; ++i) {
    const std::int64_t host = kHost0 + i * 10'000'000LL;
    map.add(camera_of(host), host + 1'000'000 + static_cast<std::int64_t>(transfer(rng)));
  }
  for (int i = 0; i < 100; i += 9) {
    const std::int64_t host = kHost0 + i * 10'000'000LL;
    const double err = static_cast<double>(map.to_host(camera_of(host)) - host);
    // Late by the 1 ms minimum transfer, give or take the few us the envelope's slope costs.
    EXPECT_GT(err, 0.9e6);
    EXPECT_LT(err, 1.3e6);
  }
  EXPECT_GT(map.residual_us(), 1000.0);  // the mean transfer above the fastest: ~3 ms
}

TEST(ClockMap, ACameraOnTheHostClockFitsZeroOffsetAndDrift) {
  ClockMap map(ClockMap::Kind::exact);
  for (int i = 0; i < 10; ++i) map.add(kHost0 + i * 5'000'000LL, kHost0 + i * 5'000'000LL);
  EXPECT_NEAR(map.offset_ns(), 0.0, 1.0);
  EXPECT_NEAR(map.drift_ppm(), 0.0, 1e-6);
  EXPECT_EQ(map.to_host(kHost0 + 777), kHost0 + 777);
}

TEST(ClockMap, ASlopeNoClockCouldHaveKeepsTheOffsetAlone) {
  // A camera that services triggers on its own 40 ms tick exposes 0-40 ms after each trigger; two
  // or three such pairs 200 ms apart give a least-squares slope of tens of thousands of ppm, which
  // extrapolated over the rest of a stack would move later frames by more than a period.
  ClockMap map(ClockMap::Kind::exact);
  const std::int64_t delays_ms[] = {2, 38, 10, 31, 5, 22, 36, 1, 17, 29, 8, 40, 13, 25};
  for (int i = 0; i < 14; ++i) {
    const std::int64_t trigger = kHost0 + i * 200'000'000LL;
    map.add(camera_of(trigger + delays_ms[i] * 1'000'000), trigger);
    EXPECT_LE(std::abs(map.drift_ppm()), ClockMap::kMaxDriftPpm) << i;
    // The next trigger's frame maps to within the tick (40 ms) of its trigger.
    const std::int64_t next = trigger + 200'000'000LL;
    EXPECT_NEAR(static_cast<double>(map.to_host(camera_of(next + delays_ms[(i + 1) % 14] * 1'000'000))),
                static_cast<double>(next), 40e6)
        << i;
  }
  // The 40 ppm clock itself is under the tick's noise here: the offset is the mean delay.
  EXPECT_NEAR(map.residual_us(), 13000.0, 3000.0);
}

TEST(ClockMap, BeforeAnyPairTheInstantIsUnchangedAndNotReady) {
  ClockMap map(ClockMap::Kind::exact);
  EXPECT_FALSE(map.ready());
  EXPECT_EQ(map.to_host(42), 42);
}

}  // namespace
}  // namespace psfcam::daemon::sync
