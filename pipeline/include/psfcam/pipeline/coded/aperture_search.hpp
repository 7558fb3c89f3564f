#pragma once
// Aperture optimisation: the genetic search of Table 3.1 for one aperture (criterion eq 3.15) and
// for an aperture pair (eq 4.9) followed by continuous refinement by gradient ascent, plus the
// randomised linear search the thesis compares against (fig 3.2).

#include <atomic>
#include <cstdint>
#include <functional>
#include <opencv2/core.hpp>
#include <vector>

#include "psfcam/pipeline/coded/criterion.hpp"

namespace psfcam::pipeline::coded {

// Table 3.1 defaults.
struct GeneticSettings {
  int grid_n = 13;         // N×N binary cells (L = N² bits)
  int population = 4000;   // S
  int keep = 400;          // M, the best kept each generation
  double crossover = 0.2;  // c1: swap each corresponding bit with this probability
  double mutation = 0.05;  // c2: flip each bit with this probability
  int generations = 80;    // G
  int threads = 2;
  std::uint64_t seed = 1;
  int min_open_cells = 1;  // a pattern must pass some light
};

struct SearchProgress {
  int generation = 0;
  long evaluations = 0;
  double best_score = 0.0;
};
using SearchCallback = std::function<void(double fraction, const SearchProgress&)>;

struct SingleSearchResult {
  cv::Mat best;             // CV_32FC1 binary pattern
  double best_score = 0.0;  // R (lower is better)
  std::vector<double> best_per_generation;
  std::vector<long> evaluations_per_generation;  // cumulative
  long evaluations = 0;
  double seconds = 0.0;
};

// Genetic search for one aperture minimising R. Deterministic for a seed, whatever the thread
// count (children are bred on one thread from the seeded generator; only evaluation is parallel).
SingleSearchResult genetic_search_single(const CriterionSettings& criterion, const GeneticSettings& ga,
                                         const SearchCallback& progress = {},
                                         const std::atomic<bool>* cancel = nullptr);

// Cumulative evaluations of the genetic search after each generation: the first generation
// scores the whole population, later ones only the population − keep new children.
std::vector<long> genetic_evaluation_counts(const GeneticSettings& ga);

// Randomised linear search: from a random pattern flip one random bit at a time and keep the flip
// when R improves, restarting from a fresh random pattern after `patience` failures in a row.
// Same evaluation budget as the genetic search with these settings (genetic_evaluation_counts),
// and the best so far is reported at the same counts, so the two curves compare point by point.
SingleSearchResult random_linear_search_single(const CriterionSettings& criterion,
                                               const GeneticSettings& budget, int patience = 400,
                                               const SearchCallback& progress = {},
                                               const std::atomic<bool>* cancel = nullptr);

// Plain random search: every evaluation scores a fresh random pattern (each cell open with
// probability ½); same budget and report counts as random_linear_search_single. The floor any
// search has to beat.
SingleSearchResult random_sampling_search_single(const CriterionSettings& criterion,
                                                 const GeneticSettings& budget,
                                                 const SearchCallback& progress = {},
                                                 const std::atomic<bool>* cancel = nullptr);

struct PairSearchSettings {
  GeneticSettings ga{11, 1000, 100, 0.2, 0.05, 30, 2, 1, 4};  // 11×11 binary pairs
  std::vector<int> refine_grids{22, 33};                      // upsample and refine up to 33×33
  int refine_iterations = 40;                                 // gradient steps per grid
  double refine_step = 0.05;                                  // initial step on the transmittance
};

struct PairSearchResult {
  cv::Mat best1, best2;       // CV_32FC1 in [0,1]
  double binary_score = 0.0;  // R after the genetic stage (11×11 binary)
  double best_score = 0.0;    // R after refinement
  std::vector<double> best_per_generation;
  std::vector<double> refine_scores;  // R after each refinement step
  long evaluations = 0;
  double seconds = 0.0;
  std::string gradient = "analytic (chain rule through the area-sampled PSF and the FFT)";
};

// R of a pair (eq 4.9) and its analytic gradient with respect to both transmittances (CV_64FC1,
// same size as the patterns; the gradient of the active hypothesis, the one attaining the min).
double pair_score_gradient(const PairSettings& criterion, const cv::Mat& t1, const cv::Mat& t2,
                           cv::Mat* grad1, cv::Mat* grad2);

PairSearchResult optimize_pair(const PairSettings& criterion, const PairSearchSettings& search,
                               const SearchCallback& progress = {},
                               const std::atomic<bool>* cancel = nullptr);

}  // namespace psfcam::pipeline::coded
