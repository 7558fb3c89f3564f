#include "psfcam/pipeline/coded/aperture_search.hpp"

#include <gtest/gtest.h>

#include <filesystem>

#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/criterion.hpp"

using namespace psfcam::pipeline::coded;
namespace optics = psfcam::optics;

namespace {
GeneticSettings small_ga(int threads) {
  GeneticSettings g;
  g.grid_n = 9;
  g.population = 120;
  g.keep = 20;
  g.generations = 8;
  g.threads = threads;
  g.seed = 7;
  return g;
}
}  // namespace

TEST(GeneticSearch, IsDeterministicForASeedWhateverTheThreadCount) {
  CriterionSettings c;
  const SingleSearchResult a = genetic_search_single(c, small_ga(1));
  const SingleSearchResult b = genetic_search_single(c, small_ga(2));
  EXPECT_EQ(cv::norm(a.best, b.best, cv::NORM_INF), 0.0);
  EXPECT_DOUBLE_EQ(a.best_score, b.best_score);
  EXPECT_EQ(a.evaluations, 120 + 7 * 100);  // S first, then S − M new children per generation
}

TEST(GeneticSearch, BestSoFarNeverGetsWorse) {
  const SingleSearchResult r = genetic_search_single(CriterionSettings{}, small_ga(2));
  ASSERT_EQ(r.best_per_generation.size(), 8u);
  for (std::size_t i = 1; i < r.best_per_generation.size(); ++i)
    EXPECT_LE(r.best_per_generation[i], r.best_per_generation[i - 1]);
}

TEST(RandomLinearSearch, SpendsTheGeneticBudgetAndReportsAtTheSameCounts) {
  // Fig 3.2 compares the two searches at equal cost: the baseline must make exactly as many
  // evaluations as the GA (120 + 7 × 100 here) and report its best so far after the same counts.
  const GeneticSettings ga = small_ga(2);
  const SingleSearchResult g = genetic_search_single(CriterionSettings{}, ga);
  const SingleSearchResult r = random_linear_search_single(CriterionSettings{}, ga, 50);
  EXPECT_EQ(r.evaluations, g.evaluations);
  EXPECT_EQ(r.evaluations_per_generation, g.evaluations_per_generation);
  EXPECT_EQ(genetic_evaluation_counts(ga), g.evaluations_per_generation);
  ASSERT_EQ(r.best_per_generation.size(), 8u);
  for (std::size_t i = 1; i < r.best_per_generation.size(); ++i)
    EXPECT_LE(r.best_per_generation[i], r.best_per_generation[i - 1]);
  // The reported best is the score of the returned pattern.
  ApertureCriterion crit(CriterionSettings{});
  EXPECT_NEAR(crit.deblur_error(r.best), r.best_score, 1e-12);
  EXPECT_DOUBLE_EQ(r.best_per_generation.back(), r.best_score);
  const SingleSearchResult s = random_sampling_search_single(CriterionSettings{}, ga);
  EXPECT_EQ(s.evaluations_per_generation, g.evaluations_per_generation);
  EXPECT_NEAR(crit.deblur_error(s.best), s.best_score, 1e-12);
}

TEST(GeneticSearch, OptimisedPatternBeatsCircularLevinAndVeeraraghavan) {
  // A reduced search (13×13, S = 600, M = 60, G = 25) at σ = 0.005 already beats the references;
  // the shipped bank runs the full Table 3.1 settings.
  CriterionSettings c;
  c.sigma = 0.005;
  GeneticSettings g;
  g.population = 600;
  g.keep = 60;
  g.generations = 25;
  const SingleSearchResult r = genetic_search_single(c, g);
  ApertureCriterion crit(c);
  EXPECT_LT(r.best_score, crit.deblur_error(optics::circular_transmittance(33)));
  EXPECT_LT(r.best_score, crit.deblur_error(optics::levin2007_transmittance()));
  EXPECT_LT(r.best_score, crit.deblur_error(optics::veeraraghavan2007_transmittance()));
}

TEST(ShippedBank, EachPatternBeatsTheReferencesAtItsSigma) {
  const std::filesystem::path bank = std::filesystem::path(PSFCAM_SOURCE_DIR) / "config/apertures";
  if (!std::filesystem::exists(bank / "index.json")) GTEST_SKIP() << "bank not generated";
  for (const char* name : {"sigma-0.001", "sigma-0.005", "sigma-0.02"}) {
    const optics::AperturePattern p = optics::load_aperture(bank / (std::string(name) + ".json"));
    CriterionSettings c;
    c.sigma = std::stod(std::string(name).substr(6));
    c.noise = NoiseModel::kShot;  // the bank is optimised under the shot-noise model
    ApertureCriterion crit(c);
    const double r = crit.deblur_error(p.transmittance);
    EXPECT_LT(r, crit.deblur_error(optics::circular_transmittance(33))) << name;
    EXPECT_LT(r, crit.deblur_error(optics::levin2007_transmittance())) << name;
    EXPECT_LT(r, crit.deblur_error(optics::veeraraghavan2007_transmittance())) << name;
  }
}

TEST(PairGradient, MatchesFiniteDifferences) {
  // Central differences with h = 1e-3 on a smooth interior point; the analytic gradient must agree
  // to 3 % of the largest component (float FFTs limit the agreement).
  PairSettings s;
  s.grid = 48;
  s.blur_px = 9;
  const int n = 7;
  cv::Mat t1(n, n, CV_32FC1), t2(n, n, CV_32FC1);
  cv::RNG rng(3);
  rng.fill(t1, cv::RNG::UNIFORM, 0.2, 0.8);
  rng.fill(t2, cv::RNG::UNIFORM, 0.2, 0.8);
  cv::Mat g1, g2;
  pair_score_gradient(s, t1, t2, &g1, &g2);
  double gmax = 0;
  cv::minMaxLoc(cv::abs(g1), nullptr, &gmax);
  const double h = 1e-3;
  for (auto [y, x] : std::vector<std::pair<int, int>>{{1, 2}, {3, 3}, {5, 1}}) {
    cv::Mat p = t1.clone(), m = t1.clone();
    p.at<float>(y, x) += h;
    m.at<float>(y, x) -= h;
    const double num =
        (pair_score_gradient(s, p, t2, nullptr, nullptr) - pair_score_gradient(s, m, t2, nullptr, nullptr)) /
        (2 * h);
    EXPECT_NEAR(g1.at<double>(y, x), num, 0.03 * gmax) << y << "," << x;
  }
}

TEST(PairSearch, RefinementDoesNotLoseScoreAndBeatsTheCircularPair) {
  PairSettings s;
  s.grid = 48;
  PairSearchSettings search;
  search.ga.population = 80;
  search.ga.keep = 16;
  search.ga.generations = 6;
  search.refine_grids = {22};
  search.refine_iterations = 10;
  const PairSearchResult r = optimize_pair(s, search);
  EXPECT_GE(r.best_score, r.binary_score);
  EXPECT_EQ(r.best1.rows, 22);
  PairCriterion crit(s);
  EXPECT_GT(r.best_score,
            crit.score(optics::circular_transmittance(33), optics::circular_transmittance(33, 1 / 1.5)));
}
