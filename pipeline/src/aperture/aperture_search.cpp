#include "psfcam/pipeline/coded/aperture_search.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <complex>
#include <limits>
#include <memory>
#include <numeric>
#include <random>
#include <stdexcept>
#include <thread>

#include "psfcam/optics/aperture.hpp"

namespace psfcam::pipeline::coded {
namespace {

using Genome = std::vector<std::uint8_t>;
// Lower is better. One scorer per thread (each owns its FFT plans).
using Scorer = std::function<double(const Genome&)>;
using ScorerFactory = std::function<Scorer()>;

cv::Mat genome_to_pattern(const Genome& g, int n, int offset = 0) {
  cv::Mat t(n, n, CV_32FC1);
  for (int i = 0; i < n * n; ++i) t.at<float>(i / n, i % n) = g[offset + i] ? 1.0f : 0.0f;
  return t;
}

class Rng {
 public:
  explicit Rng(std::uint64_t seed) : gen_(seed) {}
  double uniform() { return std::uniform_real_distribution<double>(0.0, 1.0)(gen_); }
  int index(int n) { return std::uniform_int_distribution<int>(0, n - 1)(gen_); }

 private:
  std::mt19937_64 gen_;
};

// Each of `blocks` blocks of the genome (one per aperture) keeps at least `min_open` open cells.
void ensure_open(Genome& g, int blocks, int min_open, Rng& rng) {
  const int block = static_cast<int>(g.size()) / blocks;
  for (int b = 0; b < blocks; ++b) {
    int open = 0;
    for (int i = 0; i < block; ++i) open += g[b * block + i];
    while (open < min_open) {
      const int i = b * block + rng.index(block);
      if (!g[i]) g[i] = 1, ++open;
    }
  }
}

void evaluate_all(const std::vector<Genome>& genomes, std::vector<double>& scores, std::size_t from,
                  std::vector<Scorer>& scorers) {
  const std::size_t n = genomes.size() - from;
  const std::size_t t = scorers.size();
  std::vector<std::thread> pool;
  for (std::size_t k = 1; k < t; ++k)
    pool.emplace_back([&, k] {
      for (std::size_t i = from + k; i < genomes.size(); i += t) scores[i] = scorers[k](genomes[i]);
    });
  for (std::size_t i = from; i < genomes.size(); i += t) scores[i] = scorers[0](genomes[i]);
  for (auto& th : pool) th.join();
  (void)n;
}

struct GaOutcome {
  Genome best;
  double best_score = 0;
  std::vector<double> curve;
  std::vector<long> evals;
  long evaluations = 0;
};

// Table 3.1: S random genomes; each generation keep the best M, refill to S by crossover (swap
// each corresponding bit with prob c1) and mutation (flip each bit with prob c2).
GaOutcome run_genetic(int bits, int blocks, const GeneticSettings& ga, const ScorerFactory& factory,
                      const std::function<double(double)>& report_score, const SearchCallback& progress,
                      const std::atomic<bool>* cancel) {
  if (ga.population < 2 || ga.keep < 2 || ga.keep > ga.population || ga.generations < 1)
    throw std::invalid_argument("genetic search: need population >= keep >= 2 and generations >= 1");
  Rng rng(ga.seed);
  std::vector<Scorer> scorers;
  for (int k = 0; k < std::max(1, ga.threads); ++k) scorers.push_back(factory());
  std::vector<Genome> pop(ga.population, Genome(bits));
  for (auto& g : pop) {
    for (auto& b : g) b = rng.uniform() < 0.5 ? 1 : 0;
    ensure_open(g, blocks, ga.min_open_cells, rng);
  }
  std::vector<double> scores(pop.size());
  GaOutcome out;
  std::size_t fresh_from = 0;
  for (int gen = 0; gen < ga.generations; ++gen) {
    evaluate_all(pop, scores, fresh_from, scorers);
    out.evaluations += static_cast<long>(pop.size() - fresh_from);
    std::vector<int> order(pop.size());
    std::iota(order.begin(), order.end(), 0);
    // stable: equal scores keep their order, so the run is reproducible
    std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return scores[a] < scores[b]; });
    std::vector<Genome> next;
    std::vector<double> next_scores;
    next.reserve(pop.size());
    for (int i = 0; i < ga.keep; ++i) {
      next.push_back(pop[order[i]]);
      next_scores.push_back(scores[order[i]]);
    }
    out.best = next[0];
    out.best_score = next_scores[0];
    out.curve.push_back(report_score(out.best_score));
    out.evals.push_back(out.evaluations);
    if (progress)
      progress(double(gen + 1) / ga.generations,
               SearchProgress{gen + 1, out.evaluations, report_score(out.best_score)});
    if (gen + 1 == ga.generations || (cancel && cancel->load())) break;
    while (static_cast<int>(next.size()) < ga.population) {
      const int a = rng.index(ga.keep);
      int b = rng.index(ga.keep - 1);
      if (b >= a) ++b;
      Genome c1 = next[a], c2 = next[b];
      for (int i = 0; i < bits; ++i)
        if (rng.uniform() < ga.crossover) std::swap(c1[i], c2[i]);
      for (Genome* c : {&c1, &c2}) {
        for (int i = 0; i < bits; ++i)
          if (rng.uniform() < ga.mutation) (*c)[i] ^= 1;
        ensure_open(*c, blocks, ga.min_open_cells, rng);
      }
      next.push_back(std::move(c1));
      if (static_cast<int>(next.size()) < ga.population) next.push_back(std::move(c2));
    }
    pop = std::move(next);
    scores.assign(pop.size(), 0.0);
    std::copy(next_scores.begin(), next_scores.end(), scores.begin());
    fresh_from = ga.keep;  // the kept genomes' scores are known
  }
  return out;
}

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

SingleSearchResult genetic_search_single(const CriterionSettings& criterion, const GeneticSettings& ga,
                                         const SearchCallback& progress, const std::atomic<bool>* cancel) {
  const auto t0 = std::chrono::steady_clock::now();
  const int n = ga.grid_n;
  ScorerFactory factory = [&]() -> Scorer {
    auto crit = std::make_shared<ApertureCriterion>(criterion);
    return [crit, n](const Genome& g) { return crit->deblur_error(genome_to_pattern(g, n)); };
  };
  GaOutcome o = run_genetic(
      n * n, 1, ga, factory, [](double s) { return s; }, progress, cancel);
  SingleSearchResult r;
  r.best = genome_to_pattern(o.best, n);
  r.best_score = o.best_score;
  r.best_per_generation = o.curve;
  r.evaluations_per_generation = o.evals;
  r.evaluations = o.evaluations;
  r.seconds = seconds_since(t0);
  return r;
}

std::vector<long> genetic_evaluation_counts(const GeneticSettings& ga) {
  std::vector<long> out;
  long total = 0;
  for (int gen = 0; gen < ga.generations; ++gen) {
    total += gen == 0 ? ga.population : ga.population - ga.keep;
    out.push_back(total);
  }
  return out;
}

namespace {

// Runs a sequential search for the genetic search's budget: `step` makes one evaluation and
// returns the score of the pattern it evaluated in *evaluated (the best so far is kept here), and
// the best so far is recorded at the genetic search's evaluation counts.
SingleSearchResult run_sequential(const GeneticSettings& budget, const SearchCallback& progress,
                                  const std::atomic<bool>* cancel,
                                  const std::function<double(Genome* evaluated)>& step) {
  const auto t0 = std::chrono::steady_clock::now();
  const std::vector<long> report_at = genetic_evaluation_counts(budget);
  if (report_at.empty()) throw std::invalid_argument("sequential search: need generations >= 1");
  const long total = report_at.back();
  Genome best, evaluated;
  double best_score = std::numeric_limits<double>::infinity();
  std::size_t next_report = 0;
  SingleSearchResult r;
  for (long e = 1; e <= total; ++e) {
    const double s = step(&evaluated);
    if (s < best_score) best_score = s, best = evaluated;
    if (e == report_at[next_report]) {
      r.best_per_generation.push_back(best_score);
      r.evaluations_per_generation.push_back(e);
      ++next_report;
      if (progress) progress(double(e) / total, SearchProgress{static_cast<int>(next_report), e, best_score});
      if (cancel && cancel->load()) break;
    }
  }
  r.best = genome_to_pattern(best, budget.grid_n);
  r.best_score = best_score;
  r.evaluations = r.evaluations_per_generation.back();
  r.seconds = seconds_since(t0);
  return r;
}

Genome random_genome(int bits, int min_open, Rng& rng) {
  Genome g(bits);
  for (auto& b : g) b = rng.uniform() < 0.5 ? 1 : 0;
  ensure_open(g, 1, min_open, rng);
  return g;
}

}  // namespace

SingleSearchResult random_linear_search_single(const CriterionSettings& criterion,
                                               const GeneticSettings& budget, int patience,
                                               const SearchCallback& progress,
                                               const std::atomic<bool>* cancel) {
  if (patience < 1) throw std::invalid_argument("random linear search: need patience >= 1");
  const int n = budget.grid_n, bits = n * n;
  Rng rng(budget.seed);
  ApertureCriterion crit(criterion);
  Genome cur;
  double cur_score = 0.0;
  int fails = patience;  // the first step draws the starting pattern
  return run_sequential(budget, progress, cancel, [&](Genome* evaluated) {
    if (fails >= patience) {
      cur = random_genome(bits, budget.min_open_cells, rng);
      cur_score = crit.deblur_error(genome_to_pattern(cur, n));
      fails = 0;
      *evaluated = cur;
      return cur_score;
    }
    Genome cand = cur;
    cand[rng.index(bits)] ^= 1;
    ensure_open(cand, 1, budget.min_open_cells, rng);
    const double s = crit.deblur_error(genome_to_pattern(cand, n));
    *evaluated = cand;
    if (s < cur_score)
      cur = std::move(cand), cur_score = s, fails = 0;
    else
      ++fails;
    return s;
  });
}

SingleSearchResult random_sampling_search_single(const CriterionSettings& criterion,
                                                 const GeneticSettings& budget,
                                                 const SearchCallback& progress,
                                                 const std::atomic<bool>* cancel) {
  const int n = budget.grid_n;
  Rng rng(budget.seed);
  ApertureCriterion crit(criterion);
  return run_sequential(budget, progress, cancel, [&](Genome* evaluated) {
    *evaluated = random_genome(n * n, budget.min_open_cells, rng);
    return crit.deblur_error(genome_to_pattern(*evaluated, n));
  });
}

}  // namespace psfcam::pipeline::coded

// ------------------------------------------------------------------------- pair search

namespace psfcam::pipeline::coded {
namespace {

// R = min_c M(c) and its gradient with respect to both transmittances, for continuous patterns.
// Analytic: M depends on the patterns through the OTFs (linear in the area-sampled PSF, with the
// unit-sum normalisation) and through each image's noise weight (its light); both are
// differentiated exactly. The min is handled by taking the gradient of the active hypothesis.
class PairObjective {
 public:
  PairObjective(const PairSettings& s, int pattern_n) : s_(s), n_(pattern_n), fft_(s.grid, s.grid, 1) {
    inv_a_ = inverse_prior(s.grid, s.grid, s.prior);
    blurs_.push_back(s.blur_px);
    const int steps = static_cast<int>(std::floor((s.c_max - s.c_min) / s.c_step + 1e-6));
    for (int i = 0; i <= steps; ++i) {
      const double c = s.c_min + i * s.c_step;
      if (std::abs(c - 1.0) > 1e-9) blurs_.push_back(c * s.blur_px);
    }
    for (double b : blurs_) {
      cv::Mat w;
      area_sampling_weights(n_, b).convertTo(w, CV_64FC1);
      w_.push_back(w);
    }
  }

  // Returns R; fills g1, g2 (CV_64FC1 n×n, dR/dt) when asked.
  double evaluate(const cv::Mat& t1, const cv::Mat& t2, cv::Mat* g1 = nullptr, cv::Mat* g2 = nullptr) {
    Side a = side(t1), b = side(t2);
    const double sig = s_.sigma;
    double best = 1e300;
    std::size_t best_i = 1;
    std::vector<double> q(blurs_.size(), 0.0);
    for (std::size_t i = 1; i < blurs_.size(); ++i) {
      q[i] = quad(a.k[i], b.k[i], a.k[0], b.k[0], a.s2, b.s2, nullptr);
      const double m = sig * std::sqrt(q[i]);
      if (m < best) best = m, best_i = i;
    }
    if (!g1 || !g2) return best;
    Grads gr;
    quad(a.k[best_i], b.k[best_i], a.k[0], b.k[0], a.s2, b.s2, &gr);
    const double dm_dq = sig / (2.0 * std::sqrt(std::max(q[best_i], 1e-300)));
    *g1 = (otf_grad(gr.g1d, a, best_i) + otf_grad(gr.g1s, a, 0) + noise_grad(gr.ds1, a)) * dm_dq;
    *g2 = (otf_grad(gr.g2d, b, best_i) + otf_grad(gr.g2s, b, 0) + noise_grad(gr.ds2, b)) * dm_dq;
    return best;
  }

 private:
  struct Side {
    cv::Mat p;           // effective transmittance (CV_64F)
    double alpha = 1.0;  // d t_eff / d t
    double light = 1.0, s2 = 0.0;
    std::vector<cv::Mat> k;    // OTF per blur (plain DFT of the unit-sum PSF), CV_32FC2
    std::vector<cv::Mat> psf;  // unit-sum PSF per blur, CV_64F
    std::vector<double> sum;   // PSF sum before normalisation
  };
  struct Grads {
    cv::Mat g1d, g2d, g1s, g2s;  // ∂Q/∂K̄ per OTF, CV_32FC2
    double ds1 = 0, ds2 = 0;     // ∂Q/∂σ1², ∂Q/∂σ2²
  };

  Side side(const cv::Mat& t) {
    Side sd;
    cv::Mat eff = effective_transmittance(t, s_.light);
    eff.convertTo(sd.p, CV_64FC1);
    sd.alpha =
        s_.light.contrast > 0 ? s_.light.fill_factor * (1.0 - 1.0 / s_.light.contrast) : s_.light.fill_factor;
    sd.light = cv::mean(sd.p)[0];
    const double se = effective_sigma(s_.sigma, sd.light, s_.noise);
    sd.s2 = se * se;
    const double sqn = std::sqrt(double(s_.grid) * s_.grid);
    for (std::size_t i = 0; i < blurs_.size(); ++i) {
      cv::Mat raw = w_[i] * sd.p * w_[i].t();
      const double total = cv::sum(raw)[0];
      cv::Mat psf = raw / total;
      sd.psf.push_back(psf);
      sd.sum.push_back(total);
      cv::Mat grid = wrap(psf);
      cv::Mat k;
      fft_.forward(grid, k);
      k *= sqn;
      sd.k.push_back(k);
    }
    return sd;
  }

  cv::Mat wrap(const cv::Mat& psf64) const {
    cv::Mat grid(s_.grid, s_.grid, CV_32FC1, cv::Scalar(0.0f));
    const int h = psf64.rows / 2;
    for (int y = 0; y < psf64.rows; ++y)
      for (int x = 0; x < psf64.cols; ++x)
        grid.at<float>(((y - h) % s_.grid + s_.grid) % s_.grid, ((x - h) % s_.grid + s_.grid) % s_.grid) +=
            static_cast<float>(psf64.at<double>(y, x));
    return grid;
  }

  cv::Mat unwrap(const cv::Mat& grid, int k) const {
    cv::Mat out(k, k, CV_64FC1);
    const int h = k / 2;
    for (int y = 0; y < k; ++y)
      for (int x = 0; x < k; ++x)
        out.at<double>(y, x) =
            grid.at<float>(((y - h) % s_.grid + s_.grid) % s_.grid, ((x - h) % s_.grid + s_.grid) % s_.grid);
    return out;
  }

  // Q = (1/n) Σ A|D|² / Den (eq 4.8 squared, noise-weighted), D = K1d·K2s − K2d·K1s,
  // Den = σ2²|K1d|² + σ1²|K2d|² + σ1²σ2²/A. With `g`, the Wirtinger derivatives ∂Q/∂K̄.
  double quad(const cv::Mat& k1d, const cv::Mat& k2d, const cv::Mat& k1s, const cv::Mat& k2s, double s1,
              double s2, Grads* g) const {
    const double n = double(s_.grid) * s_.grid;
    if (g) {
      for (cv::Mat* m : {&g->g1d, &g->g2d, &g->g1s, &g->g2s}) m->create(k1d.size(), CV_32FC2), m->setTo(0);
      g->ds1 = g->ds2 = 0;
    }
    const int hc = k1d.cols;
    double sum = 0;
    for (int y = 0; y < k1d.rows; ++y) {
      for (int x = 0; x < hc; ++x) {
        const float ia = inv_a_.at<float>(y, x);
        if (ia == 0.0f) continue;
        const double w = (x == 0 || (s_.grid % 2 == 0 && x == hc - 1)) ? 1.0 : 2.0;
        using C = std::complex<double>;
        auto get = [&](const cv::Mat& m) {
          const cv::Vec2f v = m.at<cv::Vec2f>(y, x);
          return C(v[0], v[1]);
        };
        const C a = get(k1d), b = get(k2d), as = get(k1s), bs = get(k2s);
        const C d = a * bs - b * as;
        const double A = 1.0 / ia, d2 = std::norm(d);
        const double den = s2 * std::norm(a) + s1 * std::norm(b) + s1 * s2 * ia;
        sum += w * A * d2 / den;
        if (g) {
          // Full-spectrum derivative per bin (no multiplicity: c2r sums the Hermitian partner).
          const double f = A / n;
          auto put = [&](cv::Mat& m, C v) { m.at<cv::Vec2f>(y, x) = {float(v.real()), float(v.imag())}; };
          put(g->g1d, f * (d * std::conj(bs) / den - d2 * s2 * a / (den * den)));
          put(g->g2d, f * (-d * std::conj(as) / den - d2 * s1 * b / (den * den)));
          put(g->g1s, f * (-d * std::conj(b) / den));
          put(g->g2s, f * (d * std::conj(a) / den));
          g->ds1 += w * f * d2 * -(std::norm(b) + s2 * ia) / (den * den);
          g->ds2 += w * f * d2 * -(std::norm(a) + s1 * ia) / (den * den);
        }
      }
    }
    return sum / n;
  }

  // dQ/dt from ∂Q/∂K̄ of one OTF: with g(x) = Σ_ξ G(ξ) e^{+2πiξx} (a c2r), dQ/dpsf(x) = 2 g(x);
  // psf = W·P·Wᵀ / S with S = ΣW·P·Wᵀ, so dQ/dP = (2/S)(Wᵀ g W − r_a r_b Σ psf·g).
  cv::Mat otf_grad(const cv::Mat& gk, const Side& sd, std::size_t i) {
    cv::Mat g;
    fft_.inverse(gk, g);
    g *= std::sqrt(double(s_.grid) * s_.grid);  // RealFft2::inverse divides by sqrt(N)
    const cv::Mat& w = w_[i];
    const cv::Mat gk64 = unwrap(g, w.rows);
    const double pg = sd.psf[i].dot(gk64);
    cv::Mat r;
    cv::reduce(w, r, 0, cv::REDUCE_SUM, CV_64FC1);  // r_a = Σ_i W_ia (1 × n)
    cv::Mat out = (w.t() * gk64 * w - r.t() * r * pg) * (2.0 / sd.sum[i]);
    return out * sd.alpha;
  }

  // Through the noise weight: σ² = σ0²/L (shot) or σ0²/L² (read), L = mean t_eff.
  cv::Mat noise_grad(double dq_ds2, const Side& sd) const {
    double ds2_dl = 0;
    if (s_.noise == NoiseModel::kShot) ds2_dl = -sd.s2 / sd.light;
    if (s_.noise == NoiseModel::kRead) ds2_dl = -2.0 * sd.s2 / sd.light;
    const double per_cell = dq_ds2 * ds2_dl * sd.alpha / (double(n_) * n_);
    return cv::Mat(n_, n_, CV_64FC1, cv::Scalar(per_cell));
  }

  PairSettings s_;
  int n_;
  RealFft2 fft_;
  cv::Mat inv_a_;
  std::vector<double> blurs_;
  std::vector<cv::Mat> w_;
};

}  // namespace

double pair_score_gradient(const PairSettings& criterion, const cv::Mat& t1, const cv::Mat& t2,
                           cv::Mat* grad1, cv::Mat* grad2) {
  if (t1.size() != t2.size() || t1.rows != t1.cols)
    throw std::invalid_argument("pair patterns must be square, one size");
  PairObjective obj(criterion, t1.rows);
  return obj.evaluate(t1, t2, grad1, grad2);
}

PairSearchResult optimize_pair(const PairSettings& criterion, const PairSearchSettings& search,
                               const SearchCallback& progress, const std::atomic<bool>* cancel) {
  const auto t0 = std::chrono::steady_clock::now();
  const int n = search.ga.grid_n;
  const int stages = 1 + static_cast<int>(search.refine_grids.size());
  ScorerFactory factory = [&]() -> Scorer {
    auto crit = std::make_shared<PairCriterion>(criterion);
    return [crit, n](const Genome& g) {
      return -crit->score(genome_to_pattern(g, n, 0), genome_to_pattern(g, n, n * n));
    };
  };
  SearchCallback ga_progress;
  if (progress) ga_progress = [&](double f, const SearchProgress& p) { progress(f / stages, p); };
  GaOutcome o = run_genetic(
      2 * n * n, 2, search.ga, factory, [](double s) { return -s; }, ga_progress, cancel);
  PairSearchResult r;
  r.best1 = genome_to_pattern(o.best, n, 0);
  r.best2 = genome_to_pattern(o.best, n, n * n);
  r.binary_score = -o.best_score;
  r.best_score = r.binary_score;
  r.best_per_generation = o.curve;
  r.evaluations = o.evaluations;
  int stage = 1;
  for (int grid_n : search.refine_grids) {
    if (cancel && cancel->load()) break;
    cv::Mat t1, t2;
    optics::resample_transmittance(r.best1, grid_n).convertTo(t1, CV_64FC1);
    optics::resample_transmittance(r.best2, grid_n).convertTo(t2, CV_64FC1);
    PairObjective obj(criterion, grid_n);
    double step = search.refine_step;
    cv::Mat g1, g2;
    cv::Mat f1, f2;
    t1.convertTo(f1, CV_32FC1);
    t2.convertTo(f2, CV_32FC1);
    double cur = obj.evaluate(f1, f2, &g1, &g2);
    for (int it = 0; it < search.refine_iterations && step > 1e-4; ++it) {
      if (cancel && cancel->load()) break;
      double gmax = 0, tmp = 0;
      cv::minMaxLoc(cv::abs(g1), nullptr, &gmax);
      cv::minMaxLoc(cv::abs(g2), nullptr, &tmp);
      gmax = std::max(gmax, tmp);
      if (!(gmax > 0)) break;
      // Projected gradient ascent on R with backtracking: a step is kept only if R grows.
      cv::Mat n1, n2;
      cv::Mat(cv::max(cv::min(t1 + g1 * (step / gmax), 1.0), 0.0)).convertTo(n1, CV_32FC1);
      cv::Mat(cv::max(cv::min(t2 + g2 * (step / gmax), 1.0), 0.0)).convertTo(n2, CV_32FC1);
      ++r.evaluations;
      cv::Mat ng1, ng2;
      const double cand = obj.evaluate(n1, n2, &ng1, &ng2);
      if (cand > cur && cv::sum(n1)[0] > 0 && cv::sum(n2)[0] > 0) {
        n1.convertTo(t1, CV_64FC1);
        n2.convertTo(t2, CV_64FC1);
        g1 = ng1, g2 = ng2, cur = cand;
        step *= 1.3;
      } else {
        step *= 0.5;
      }
      r.refine_scores.push_back(cur);
      if (progress)
        progress((stage + double(it + 1) / search.refine_iterations) / stages,
                 SearchProgress{search.ga.generations + it + 1, r.evaluations, cur});
    }
    t1.convertTo(r.best1, CV_32FC1);
    t2.convertTo(r.best2, CV_32FC1);
    r.best_score = cur;
    ++stage;
  }
  r.seconds = seconds_since(t0);
  return r;
}

}  // namespace psfcam::pipeline::coded
