// Diffusion-size search (thesis eq 5.7–5.9): R_s = H[F1 ⊗ D_s − F2] for every sampled s, aggregated
// locally, S = argmin_s with sub-sample refinement.
//
// Every hypothesis reuses the two spectra: with A = H·F1 and B = H·F2 computed once,
// R_s = IFFT(A·D_s − B), so a hypothesis costs one inverse FFT plus O(N) work. D_s is real (the
// kernels are point-symmetric); the Gaussian's spectrum is the outer product of two 1-D spectra.
#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <numbers>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "psfcam/optics/diffuser.hpp"
#include "psfcam/pipeline/blur_search.hpp"
#include "psfcam/pipeline/coded/spectral.hpp"
#include "psfcam/pipeline/diffusion/diffusion_pair.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::diffusion {
namespace {

// Real DFT of a centred, symmetric 1-D kernel on a period of n samples, bins 0..bins−1.
std::vector<double> symmetric_kernel_dft(const cv::Mat& kernel_1d, int n, int bins) {
  const int half = kernel_1d.cols / 2;
  const float* k = kernel_1d.ptr<float>(0);
  std::vector<double> out(static_cast<std::size_t>(bins));
  for (int f = 0; f < bins; ++f) {
    double acc = k[half];
    for (int i = 1; i <= half; ++i) {
      acc += 2.0 * k[half + i] * std::cos(2.0 * std::numbers::pi * f * i / n);
    }
    out[static_cast<std::size_t>(f)] = acc;
  }
  return out;
}

// Diffusion kernel spectrum D_s on the half-spectrum grid (CV_32FC1 rows × (cols/2+1)).
cv::Mat diffusion_spectrum(optics::DiffuserProfile profile, double size_px, coded::RealFft2& fft) {
  const int rows = fft.rows();
  const int hc = fft.spectrum_cols();
  cv::Mat d(rows, hc, CV_32FC1);
  if (profile == optics::DiffuserProfile::kGaussian) {
    const cv::Mat k1 = optics::gaussian_kernel_1d(size_px);
    const std::vector<double> dx = symmetric_kernel_dft(k1, fft.cols(), hc);
    const std::vector<double> dy = symmetric_kernel_dft(k1, rows, rows);
    for (int y = 0; y < rows; ++y) {
      float* row = d.ptr<float>(y);
      for (int x = 0; x < hc; ++x)
        row[x] = static_cast<float>(dy[static_cast<std::size_t>(y)] * dx[static_cast<std::size_t>(x)]);
    }
    return d;
  }
  const cv::Mat otf = coded::psf_to_otf(optics::pillbox_kernel(size_px), fft);
  cv::Mat parts[2];
  cv::split(otf, parts);
  return parts[0];  // a point-symmetric kernel has a real spectrum
}

// Difference-of-Gaussians band-pass H(ξ) = exp(−2π²σi²|ξ|²) − exp(−2π²σo²|ξ|²), ξ in cycles/px.
cv::Mat dog_spectrum(int rows, int cols, double inner_px, double outer_px) {
  const int hc = cols / 2 + 1;
  cv::Mat h(rows, hc, CV_32FC1);
  const double ki = 2.0 * std::numbers::pi * std::numbers::pi * inner_px * inner_px;
  const double ko = 2.0 * std::numbers::pi * std::numbers::pi * outer_px * outer_px;
  for (int y = 0; y < rows; ++y) {
    const double fy = (y <= rows / 2 ? y : y - rows) / static_cast<double>(rows);
    float* row = h.ptr<float>(y);
    for (int x = 0; x < hc; ++x) {
      const double fx = x / static_cast<double>(cols);
      const double f2 = fx * fx + fy * fy;
      row[x] = static_cast<float>(std::exp(-ki * f2) - std::exp(-ko * f2));
    }
  }
  return h;
}

// Mean over all rows·cols frequencies of a half-spectrum quantity (columns other than DC and
// Nyquist stand for two bins).
double full_spectrum_mean(const cv::Mat& half, int cols) {
  const int hc = half.cols;
  double total = 0.0;
  for (int y = 0; y < half.rows; ++y) {
    const float* row = half.ptr<float>(y);
    for (int x = 0; x < hc; ++x) {
      const bool single = x == 0 || (cols % 2 == 0 && x == hc - 1);
      total += (single ? 1.0 : 2.0) * row[x];
    }
  }
  return total / (static_cast<double>(half.rows) * cols);
}

void multiply_real(const cv::Mat& complex, const cv::Mat& real, cv::Mat& out) {
  out.create(complex.size(), CV_32FC2);
  for (int y = 0; y < complex.rows; ++y) {
    const float* c = complex.ptr<float>(y);
    const float* r = real.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < complex.cols; ++x) {
      o[2 * x] = c[2 * x] * r[x];
      o[2 * x + 1] = c[2 * x + 1] * r[x];
    }
  }
}

// out = a·d − b (a, b complex, d real)
void residual_spectrum(const cv::Mat& a, const cv::Mat& d, const cv::Mat& b, cv::Mat& out) {
  out.create(a.size(), CV_32FC2);
  for (int y = 0; y < a.rows; ++y) {
    const float* pa = a.ptr<float>(y);
    const float* pb = b.ptr<float>(y);
    const float* pd = d.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < a.cols; ++x) {
      o[2 * x] = pa[2 * x] * pd[x] - pb[2 * x];
      o[2 * x + 1] = pa[2 * x + 1] * pd[x] - pb[2 * x + 1];
    }
  }
}

void validate(const cv::Mat& clear, const cv::Mat& diffused, const DiffusionSearchParams& p) {
  if (clear.empty() || clear.type() != CV_32FC1) throw PipelineError("clear", "expected a CV_32FC1 image");
  if (diffused.size() != clear.size() || diffused.type() != CV_32FC1) {
    throw PipelineError("diffused", "expected a CV_32FC1 image of the clear image's size");
  }
  if (p.sizes_px.empty()) throw PipelineError("sizes_px", "no diffusion sizes to search");
  for (std::size_t i = 0; i < p.sizes_px.size(); ++i) {
    if (!(p.sizes_px[i] >= 0.0) || !std::isfinite(p.sizes_px[i]) ||
        (i > 0 && !(p.sizes_px[i] > p.sizes_px[i - 1]))) {
      throw PipelineError("sizes_px", "diffusion sizes must be finite, ≥ 0 and increasing");
    }
  }
  for (double s : p.outside_sizes_px) {
    if (!(s >= 0.0) || !std::isfinite(s))
      throw PipelineError("outside_sizes_px", "diffusion sizes must be finite and ≥ 0");
  }
  if (!(p.pad_for_size_px >= 0.0) || !std::isfinite(p.pad_for_size_px))
    throw PipelineError("pad_for_size_px", "must be finite and ≥ 0");
  if (!p.mean_weights.empty() && p.mean_weights.size() != p.sizes_px.size() + p.outside_sizes_px.size())
    throw PipelineError("mean_weights", "one weight per size and outside size");
  for (double w : p.mean_weights)
    if (!(w > 0.0) || !std::isfinite(w)) throw PipelineError("mean_weights", "must be positive");
  if (p.window_radius_px < 0) throw PipelineError("window_radius_px", "must be ≥ 0");
  if (!(p.highpass_inner_px >= 0.0)) throw PipelineError("highpass_inner_px", "must be ≥ 0");
  if (p.highpass_outer_px < 0.0 ||
      (p.highpass_outer_px > 0.0 && p.highpass_outer_px <= p.highpass_inner_px)) {
    throw PipelineError("highpass_outer_px", "must be 0 (automatic) or larger than highpass_inner_px");
  }
}

}  // namespace

double estimate_noise_sigma(const cv::Mat& image) {
  CV_Assert(image.type() == CV_32FC1);
  if (image.rows < 3 || image.cols < 3) return 0.0;
  const cv::Mat mask = (cv::Mat_<float>(3, 3) << 1, -2, 1, -2, 4, -2, 1, -2, 1);
  cv::Mat response;
  cv::filter2D(image, response, CV_32F, mask, cv::Point(-1, -1), 0.0, cv::BORDER_REFLECT);
  cv::Mat inner = cv::abs(response(cv::Rect(1, 1, image.cols - 2, image.rows - 2)));
  std::vector<float> v;
  v.reserve(inner.total());
  for (int y = 0; y < inner.rows; ++y) {
    const float* r = inner.ptr<float>(y);
    for (int x = 0; x < inner.cols; ++x)
      if (std::isfinite(r[x])) v.push_back(r[x]);
  }
  if (v.empty()) return 0.0;
  auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  // median |N(0, 36σ²)| = 0.6745·6σ
  return static_cast<double>(*mid) / (0.6745 * 6.0);
}

namespace {

// Both images padded, transformed and band-passed once; every hypothesis reuses them.
struct PreparedPair {
  std::unique_ptr<coded::RealFft2> fft;
  cv::Mat a;   // H·F1
  cv::Mat b;   // H·F2
  cv::Mat h2;  // |H|²
  cv::Rect frame;
  int cols = 0;
};

double outer_sigma_for(const DiffusionSearchParams& params) {
  // 8 px: on the simulator's relief (pillbox radii 4–20 px) an outer σ of 8 px gave 0.19 mm RMSE,
  // 16 px 0.21 mm and 40 px (twice the largest kernel) 0.33 mm — the band around a few pixels
  // carries the diffusion signal, the lowest frequencies mostly texture-independent shading
  const double outer = params.highpass_outer_px > 0.0 ? params.highpass_outer_px : 8.0;
  return std::max(outer, params.highpass_inner_px + 1.0);
}

PreparedPair prepare(const cv::Mat& clear, const cv::Mat& diffused, const DiffusionSearchParams& params,
                     double outer_px) {
  PreparedPair p;
  // the outside sizes and pad_for_size_px too: a narrowed search then uses the full one's transform
  double s_max = std::max(params.sizes_px.back(), params.pad_for_size_px);
  for (double s : params.outside_sizes_px) s_max = std::max(s_max, s);
  // Reflect-pad by the widest kernel plus the window so that the circular convolution of the FFT
  // never wraps image content from one side onto the other inside the frame.
  // The window is applied after cropping (with reflected edges), so only the kernel needs room:
  // a Gaussian's tail beyond 3σ holds 0.3 % of its energy, and that wraps onto reflected content.
  const int reach = params.profile == optics::DiffuserProfile::kGaussian
                        ? static_cast<int>(std::ceil(3.0 * s_max))
                        : static_cast<int>(std::ceil(s_max + 1.0));
  const int margin = reach + 4;
  const int rows = coded::fft_friendly_size(clear.rows + 2 * margin);
  const int cols = coded::fft_friendly_size(clear.cols + 2 * margin);
  const int extra_y = rows - clear.rows - 2 * margin;
  const int extra_x = cols - clear.cols - 2 * margin;
  cv::Mat pad1;
  cv::Mat pad2;
  cv::copyMakeBorder(clear, pad1, margin, margin + extra_y, margin, margin + extra_x, cv::BORDER_REFLECT_101);
  cv::copyMakeBorder(diffused, pad2, margin, margin + extra_y, margin, margin + extra_x,
                     cv::BORDER_REFLECT_101);
  p.fft = std::make_unique<coded::RealFft2>(rows, cols, 1);
  cv::Mat spec1;
  cv::Mat spec2;
  p.fft->forward(pad1, spec1);
  p.fft->forward(pad2, spec2);
  const cv::Mat h = dog_spectrum(rows, cols, params.highpass_inner_px, outer_px);
  multiply_real(spec1, h, p.a);
  multiply_real(spec2, h, p.b);
  cv::multiply(h, h, p.h2);
  p.frame = cv::Rect(margin, margin, clear.cols, clear.rows);
  p.cols = cols;
  return p;
}

// σ²·mean|H·D|²: the energy white noise of std σ leaves after H and D.
double noise_energy(const PreparedPair& p, const cv::Mat& d, double sigma) {
  cv::Mat hd2;
  cv::multiply(p.h2, d.mul(d), hd2);
  return sigma * sigma * full_spectrum_mean(hd2, p.cols);
}

// One thread's transform and buffers: the hypotheses run in parallel, one per worker, each on a
// single-threaded transform (on two cores better than one transform threaded: its passes are too
// short to share well), so a hypothesis's energy is the same whichever worker computes it.
struct SearchWorker {
  std::unique_ptr<coded::RealFft2> own;  // the workers after the first; the first uses the pair's
  coded::RealFft2* fft = nullptr;
  cv::Mat residual_spec, residual, squared, energy;
};

std::vector<SearchWorker> make_workers(PreparedPair& p, int count) {
  std::vector<SearchWorker> workers(static_cast<std::size_t>(count));
  for (std::size_t t = 0; t < workers.size(); ++t) {
    if (t > 0) workers[t].own = std::make_unique<coded::RealFft2>(p.fft->rows(), p.fft->cols(), 1);
    workers[t].fft = t > 0 ? workers[t].own.get() : p.fft.get();
  }
  return workers;
}

// Eq 5.7–5.8 for size s: the locally aggregated residual energy, less what F1's noise leaves.
void hypothesis_energy(const PreparedPair& p, double size_px, const DiffusionSearchParams& params,
                       double noise_sigma, SearchWorker& w) {
  const cv::Mat d = diffusion_spectrum(params.profile, size_px, *w.fft);
  residual_spectrum(p.a, d, p.b, w.residual_spec);
  w.fft->inverse(w.residual_spec, w.residual);
  cv::multiply(w.residual(p.frame), w.residual(p.frame), w.squared);
  aggregate_local(w.squared, w.energy, params.window_radius_px);
  // E[noise of F1 after H and D_s] = σ²·mean|H·D_s|²: subtract it so that larger s (which
  // smooths F1's noise away) is not favoured
  w.energy -= noise_energy(p, d, noise_sigma);
}

// A narrowed search's extra terms: Σ (w − 1)·E over the searched sizes and Σ w·E over the outside
// ones (w their mean_weights), and the least energy of the outside sizes.
struct OutsideEnergies {
  cv::Mat sum;
  cv::Mat least;
  int count = 0;        // outside sizes added
  double weight = 0.0;  // Σ of the weights added
  void add(const cv::Mat& energy, double w, bool outside) {
    if (w != 0.0) {
      if (sum.empty())
        sum = energy * w;
      else
        cv::scaleAdd(energy, w, sum, sum);
      weight += w;
    }
    if (!outside) return;
    if (count++ == 0)
      least = energy.clone();
    else
      cv::min(least, energy, least);
  }
};

// A narrowed search's confidence: the energy curve's mean over the full range (the sizes searched
// and, weighted for the left-out sizes they stand for, the outside ones), so that the score
// means what the full search's does; 0 where the best size lies outside the searched sizes (an
// outside size explains the patch better, or the best is an end the full range goes on beyond).
void narrowed_confidence(const HypothesisSearch& search, const OutsideEnergies& outside,
                         const DiffusionSearchParams& params, double noise_floor,
                         DiffusionSearchResult& result) {
  const double n = search.added();
  const double total = n + outside.weight;
  const cv::Mat mean_in = search.mean_energy();
  const cv::Mat& best = search.min_energy();
  const cv::Mat& k = search.best_index();
  cv::Mat conf(best.size(), CV_32FC1);
  cv::Mat beyond(best.size(), CV_8UC1, cv::Scalar(0));
  for (int y = 0; y < conf.rows; ++y) {
    const float* m = mean_in.ptr<float>(y);
    const float* b = best.ptr<float>(y);
    const int* ky = k.ptr<int>(y);
    const float* s = outside.sum.empty() ? nullptr : outside.sum.ptr<float>(y);
    const float* l = outside.count > 0 ? outside.least.ptr<float>(y) : nullptr;
    float* o = conf.ptr<float>(y);
    uchar* out = beyond.ptr<uchar>(y);
    for (int x = 0; x < conf.cols; ++x) {
      const bool cut_end = (params.open_below && ky[x] == 0) || (params.open_above && ky[x] == n - 1);
      out[x] = (cut_end || (l && l[x] < b[x])) ? 255 : 0;
      const double mean = (n * m[x] + (s ? s[x] : 0.0)) / total;
      const double denom = mean + noise_floor;
      const bool scored = ky[x] >= 0 && !out[x] && denom > 0.0;
      o[x] = scored ? static_cast<float>(std::clamp((mean - b[x]) / denom, 0.0, 1.0)) : 0.0f;
    }
  }
  result.confidence = conf;
  result.at_range_end |= beyond;
  result.outside_fraction =
      static_cast<double>(cv::countNonZero(beyond)) / static_cast<double>(beyond.total());
}

}  // namespace

DiffusionSearchResult estimate_diffusion_sizes(const cv::Mat& clear, const cv::Mat& diffused,
                                               const DiffusionSearchParams& params,
                                               const ProgressFn& progress, const std::atomic<bool>* cancel) {
  validate(clear, diffused, params);
  DiffusionSearchResult result;
  result.highpass_outer_px = outer_sigma_for(params);
  result.noise_sigma = params.noise_sigma >= 0.0 ? params.noise_sigma : estimate_noise_sigma(clear);
  PreparedPair p = prepare(clear, diffused, params, result.highpass_outer_px);
  result.fft_size = cv::Size(p.fft->cols(), p.fft->rows());

  const int n = static_cast<int>(params.sizes_px.size());
  // the searched sizes, then the outside ones a narrowed search still costs
  std::vector<double> costed = params.sizes_px;
  costed.insert(costed.end(), params.outside_sizes_px.begin(), params.outside_sizes_px.end());
  const int total = static_cast<int>(costed.size());
  std::vector<SearchWorker> workers = make_workers(p, std::clamp(params.fft_threads, 1, total));
  const int count = static_cast<int>(workers.size());
  result.fft_threads = count;
  HypothesisSearch search(clear.size(), n);
  OutsideEnergies outside;
  // Rounds of one hypothesis per worker; the energies go into the search in order.
  for (int k0 = 0; k0 < total; k0 += count) {
    throw_if_cancelled(cancel, "the diffusion search");
    const int m = std::min(count, total - k0);
    cv::parallel_for_(
        cv::Range(0, m),
        [&](const cv::Range& range) {
          for (int t = range.start; t < range.end; ++t)
            hypothesis_energy(p, costed[static_cast<std::size_t>(k0 + t)], params, result.noise_sigma,
                              workers[static_cast<std::size_t>(t)]);
        },
        m);
    for (int t = 0; t < m; ++t) {
      const cv::Mat& energy = workers[static_cast<std::size_t>(t)].energy;
      const int j = k0 + t;
      const double w = params.mean_weights.empty() ? 1.0 : params.mean_weights[static_cast<std::size_t>(j)];
      if (j < n) search.add(energy);
      if (j >= n || w != 1.0) outside.add(energy, j < n ? w - 1.0 : w, j >= n);
      if (progress) progress(static_cast<double>(k0 + t + 1) / total, "diffusion search");
    }
  }

  {  // the fit's figure: the mean over the pixels of the least energy any size left
    const cv::Mat& least = search.min_energy();
    const cv::Mat known = least == least;  // NaN never compares equal
    result.mean_min_energy = cv::countNonZero(known) > 0 ? cv::mean(least, known)[0] : 0.0;
  }
  const cv::Mat index = search.refined_index();
  result.size_px = index_to_value(index, params.sizes_px);
  // What noise alone leaves at the right size is F2's noise through H (F1's was subtracted). A patch
  // whose energy curve does not rise well above ~10× that is no better than a guess: blank patches
  // fluctuate by a good fraction of it from one hypothesis to the next.
  const double floor = 10.0 * result.noise_sigma * result.noise_sigma * full_spectrum_mean(p.h2, p.cols);
  result.at_range_end = search.at_range_end();
  if (outside.count > 0 || outside.weight > 0.0 || params.open_below || params.open_above)
    narrowed_confidence(search, outside, params, floor, result);
  else
    result.confidence = search.confidence(floor);
  return result;
}

}  // namespace psfcam::pipeline::diffusion
