#include "psfcam/pipeline/coded/pair_dfd.hpp"

#include "psfcam/pipeline/coded/deconvolution.hpp"

#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <map>
#include <memory>
#include <set>

namespace psfcam::pipeline::coded {

BlurMap same_focus_blur_map() {
  return [](double v) { return std::make_pair(v, v); };
}

cv::Mat register_affine(const cv::Mat& fixed, const cv::Mat& moving, bool* converged) {
  cv::Mat warp = cv::Mat::eye(2, 3, CV_32F);
  // ECC on a half-size copy: the shift between aperture swaps is a few pixels, and half size is
  // 4× cheaper; the translation is scaled back afterwards.
  cv::Mat a, b;
  cv::pyrDown(fixed, a);
  cv::pyrDown(moving, b);
  try {
    cv::findTransformECC(a, b, warp, cv::MOTION_AFFINE,
                         cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 60, 1e-5),
                         cv::noArray(), 5);
    warp.at<float>(0, 2) *= 2.0f;
    warp.at<float>(1, 2) *= 2.0f;
    if (converged) *converged = true;
  } catch (const cv::Exception&) {
    warp = cv::Mat::eye(2, 3, CV_32F);
    if (converged) *converged = false;
  }
  return warp;
}

double cubic_minimum(const double* x, const double* w, int n, double lo, double hi) {
  if (n < 4) {
    // too few samples for a cubic: keep the best sample
    int b = 0;
    for (int i = 1; i < n; ++i) if (w[i] < w[b]) b = i;
    return x[b];
  }
  // Normal equations of the least-squares cubic in t = x − x0 (well conditioned for 5 points).
  const double x0 = x[n / 2];
  cv::Matx44d ata = cv::Matx44d::zeros();
  cv::Vec4d atb(0, 0, 0, 0);
  for (int i = 0; i < n; ++i) {
    const double t = x[i] - x0;
    const double p[4] = {1, t, t * t, t * t * t};
    for (int r = 0; r < 4; ++r) {
      atb[r] += p[r] * w[i];
      for (int c = 0; c < 4; ++c) ata(r, c) += p[r] * p[c];
    }
  }
  const cv::Vec4d c = ata.solve(atb, cv::DECOMP_SVD);
  auto f = [&](double t) { return c[0] + t * (c[1] + t * (c[2] + t * c[3])); };
  double best_t = lo - x0, best_v = f(lo - x0);
  const double v_hi = f(hi - x0);
  if (v_hi < best_v) best_t = hi - x0, best_v = v_hi;
  // stationary points: 3c3 t² + 2c2 t + c1 = 0
  const double qa = 3 * c[3], qb = 2 * c[2], qc = c[1];
  std::vector<double> roots;
  if (std::abs(qa) < 1e-15) {
    if (std::abs(qb) > 1e-15) roots.push_back(-qc / qb);
  } else {
    const double disc = qb * qb - 4 * qa * qc;
    if (disc >= 0) {
      roots.push_back((-qb + std::sqrt(disc)) / (2 * qa));
      roots.push_back((-qb - std::sqrt(disc)) / (2 * qa));
    }
  }
  for (double t : roots) {
    if (t + x0 < lo || t + x0 > hi) continue;
    const double v = f(t);
    if (v < best_v) best_v = v, best_t = t;
  }
  return best_t + x0;
}

namespace {

struct Evaluation {
  cv::Mat w;        // aggregated residual (image size)
  cv::Mat f0;       // deblurred estimate (image size)
};

class PairEvaluator {
 public:
  PairEvaluator(const cv::Mat& i1, const cv::Mat& i2, const cv::Mat& t1, const cv::Mat& t2,
                int max_kernel_px, const PairDfdSettings& s)
      : t1_(t1), t2_(t2), s_(s) {
    const int margin = max_kernel_px + 8;
    cv::Mat p1 = pad_and_taper(i1, margin, &roi_);
    cv::Mat p2 = pad_and_taper(i2, margin, nullptr);
    fft_ = std::make_unique<RealFft2>(p1.rows, p1.cols, s.threads);
    fft_->forward(p1, f1_);  // image spectra are computed once and reused by every hypothesis
    fft_->forward(p2, f2_);
    inv_a_ = inverse_prior(p1.rows, p1.cols, s.prior);
  }

  Evaluation evaluate(double b1, double b2) {
    const cv::Mat k1 = psf_to_otf(pattern_psf(t1_, b1), *fft_);
    const cv::Mat k2 = psf_to_otf(pattern_psf(t2_, b2), *fft_);
    const float w1 = float(1.0 / (s_.sigma1 * s_.sigma1)), w2 = float(1.0 / (s_.sigma2 * s_.sigma2));
    cv::Mat f0(f1_.size(), CV_32FC2), r1(f1_.size(), CV_32FC2), r2(f1_.size(), CV_32FC2);
    for (int y = 0; y < f1_.rows; ++y) {
      const cv::Vec2f* a = f1_.ptr<cv::Vec2f>(y);
      const cv::Vec2f* b = f2_.ptr<cv::Vec2f>(y);
      const cv::Vec2f* ka = k1.ptr<cv::Vec2f>(y);
      const cv::Vec2f* kb = k2.ptr<cv::Vec2f>(y);
      const float* ia = inv_a_.ptr<float>(y);
      cv::Vec2f* o = f0.ptr<cv::Vec2f>(y);
      cv::Vec2f* ra = r1.ptr<cv::Vec2f>(y);
      cv::Vec2f* rb = r2.ptr<cv::Vec2f>(y);
      for (int x = 0; x < f1_.cols; ++x) {
        // eq 4.3 with each image weighted by its own noise (σ1 = σ2 gives eq 4.3 exactly):
        // F̂0 = (F1K̄1/σ1² + F2K̄2/σ2²) / (|K1|²/σ1² + |K2|²/σ2² + 1/A)
        const float nr = w1 * (a[x][0] * ka[x][0] + a[x][1] * ka[x][1]) + w2 * (b[x][0] * kb[x][0] + b[x][1] * kb[x][1]);
        const float ni = w1 * (a[x][1] * ka[x][0] - a[x][0] * ka[x][1]) + w2 * (b[x][1] * kb[x][0] - b[x][0] * kb[x][1]);
        const float den = w1 * (ka[x][0] * ka[x][0] + ka[x][1] * ka[x][1]) +
                          w2 * (kb[x][0] * kb[x][0] + kb[x][1] * kb[x][1]) + ia[x];
        const float inv = den > 0 ? 1.0f / den : 0.0f;
        const float fr = nr * inv, fi = ni * inv;
        o[x] = {fr, fi};
        // residuals F̂0·K_i − F_i (eq 4.12)
        ra[x] = {fr * ka[x][0] - fi * ka[x][1] - a[x][0], fr * ka[x][1] + fi * ka[x][0] - a[x][1]};
        rb[x] = {fr * kb[x][0] - fi * kb[x][1] - b[x][0], fr * kb[x][1] + fi * kb[x][0] - b[x][1]};
      }
    }
    cv::Mat s1, s2, sf;
    fft_->inverse(r1, s1);
    fft_->inverse(r2, s2);
    fft_->inverse(f0, sf);
    Evaluation e;
    // W = Σ_i |r_i| / σ_i (in units of σ1), aggregated by a box window (eq 4.13)
    cv::Mat w = cv::abs(s1(roi_)) + cv::abs(s2(roi_)) * float(s_.sigma1 / s_.sigma2);
    cv::boxFilter(w, e.w, CV_32F, cv::Size(s_.window_px, s_.window_px), cv::Point(-1, -1), true,
                  cv::BORDER_REFLECT);
    e.f0 = sf(roi_).clone();
    return e;
  }

  cv::Size size() const { return roi_.size(); }

 private:
  cv::Mat t1_, t2_;
  PairDfdSettings s_;
  cv::Rect roi_;
  std::unique_ptr<RealFft2> fft_;
  cv::Mat f1_, f2_, inv_a_;
};

}  // namespace

PairDfdResult pair_dfd(const cv::Mat& image1, const cv::Mat& image2, const cv::Mat& pattern1,
                       const cv::Mat& pattern2, const BlurMap& blur_of, const PairDfdSettings& s,
                       const std::function<void(double)>& progress, const std::atomic<bool>* cancel) {
  if (image1.empty() || image1.type() != CV_32FC1 || image2.type() != CV_32FC1 || image1.size() != image2.size())
    throw std::invalid_argument("pair_dfd: expected two CV_32FC1 images of one size");
  if (!(s.value_max >= s.value_min) || !(s.coarse_step > 0) || !(s.fine_step > 0))
    throw std::invalid_argument("pair_dfd: bad hypothesis range or steps");
  if (s.window_px < 1 || s.window_px % 2 == 0) throw std::invalid_argument("pair_dfd: window_px must be odd");
  using clock = std::chrono::steady_clock;
  const auto t0 = clock::now();
  PairDfdResult out;
  nlohmann::json timing;

  // 1. registration and brightness
  cv::Mat moving = image2.clone();
  if (s.match_brightness) {
    const double m1 = cv::mean(image1)[0], m2 = cv::mean(moving)[0];
    if (m2 > 0) moving *= m1 / m2;
    out.report["brightness_scale_2"] = m2 > 0 ? m1 / m2 : 1.0;
  }
  out.affine = cv::Mat::eye(2, 3, CV_32F);
  if (s.register_pair) {
    bool ok = false;
    out.affine = register_affine(image1, moving, &ok);
    cv::warpAffine(moving, moving, out.affine, moving.size(), cv::INTER_LINEAR | cv::WARP_INVERSE_MAP,
                   cv::BORDER_REFLECT);
    out.report["registration"] = {{"method", "ECC affine (half size)"}, {"converged", ok},
                                  {"shift_px", {out.affine.at<float>(0, 2), out.affine.at<float>(1, 2)}}};
  } else {
    out.report["registration"] = {{"method", "none"}};
  }
  out.registered2 = moving;
  timing["register_s"] = std::chrono::duration<double>(clock::now() - t0).count();

  // 2. hypotheses: coarse pass over the scene range
  std::set<double> coarse;
  const int n_coarse = std::max(1, static_cast<int>(std::floor((s.value_max - s.value_min) / s.coarse_step + 1e-9)) + 1);
  for (int i = 0; i < n_coarse; ++i) coarse.insert(s.value_min + i * s.coarse_step);
  if (*coarse.rbegin() < s.value_max - 1e-9) coarse.insert(s.value_max);
  double kmax = 0;
  for (double v : {s.value_min, s.value_max}) {
    const auto [a, b] = blur_of(v);
    kmax = std::max({kmax, std::abs(a), std::abs(b)});
  }
  PairEvaluator ev(image1, moving, pattern1, pattern2, static_cast<int>(std::ceil(kmax)) + 2, s);
  std::map<double, cv::Mat> wmaps;
  cv::Mat best_w(ev.size(), CV_32FC1, cv::Scalar(std::numeric_limits<float>::infinity()));
  cv::Mat best_f(ev.size(), CV_32FC1, cv::Scalar(0.0f));
  cv::Mat best_v(ev.size(), CV_32FC1, cv::Scalar(0.0f));
  const int budget = std::max<int>(s.max_hypotheses, static_cast<int>(coarse.size()));
  int done = 0;
  auto run = [&](double v) {
    const auto [b1, b2] = blur_of(v);
    Evaluation e = ev.evaluate(b1, b2);
    cv::Mat better = e.w < best_w;
    e.w.copyTo(best_w, better);
    e.f0.copyTo(best_f, better);
    best_v.setTo(static_cast<float>(v), better);
    wmaps[v] = e.w;
    ++done;
    if (progress) progress(std::min(0.95, double(done) / budget));
  };
  const auto t1 = clock::now();
  for (double v : coarse) {
    if (cancel && cancel->load()) break;
    run(v);
  }
  // 3. fine pass around the coarse values pixels actually chose (coarse-to-fine)
  std::map<double, long> votes;
  for (int y = 0; y < best_v.rows; ++y)
    for (int x = 0; x < best_v.cols; ++x) ++votes[best_v.at<float>(y, x)];
  std::vector<std::pair<long, double>> ranked;
  for (const auto& [v, n] : votes) ranked.emplace_back(n, v);
  std::sort(ranked.rbegin(), ranked.rend());
  const long min_votes = static_cast<long>(0.002 * best_v.total());
  int added = 0;
  if (s.fine_step < s.coarse_step) {
    for (const auto& [n, v] : ranked) {
      if (n < min_votes) break;
      for (double f = s.fine_step; f < s.coarse_step - 1e-9; f += s.fine_step) {
        for (double cand : {v - f, v + f}) {
          if (cand < s.value_min - 1e-9 || cand > s.value_max + 1e-9) continue;
          bool known = false;
          for (const auto& [k, m] : wmaps) if (std::abs(k - cand) < 1e-6) known = true;
          if (known || static_cast<int>(wmaps.size()) >= budget) continue;
          if (cancel && cancel->load()) break;
          run(cand);
          ++added;
        }
      }
    }
  }
  timing["hypotheses_s"] = std::chrono::duration<double>(clock::now() - t1).count();

  // 4. per pixel: argmin, cubic refinement over d−2 … d+2, confidence vs the runner-up
  const auto t2 = clock::now();
  std::vector<double> vals;
  std::vector<const cv::Mat*> maps;
  for (const auto& [v, m] : wmaps) vals.push_back(v), maps.push_back(&m);
  out.hypotheses = vals;
  const int h = static_cast<int>(vals.size());
  out.value.create(ev.size(), CV_32FC1);
  out.confidence.create(ev.size(), CV_32FC1);
  std::vector<double> wv(h);
  for (int y = 0; y < out.value.rows; ++y) {
    for (int x = 0; x < out.value.cols; ++x) {
      int bi = 0;
      for (int i = 0; i < h; ++i) {
        wv[i] = maps[i]->at<float>(y, x);
        if (wv[i] < wv[bi]) bi = i;
      }
      const int lo = std::max(0, bi - 2), hi = std::min(h - 1, bi + 2);
      double refined = vals[bi];
      if (hi - lo + 1 >= 4)
        refined = cubic_minimum(&vals[lo], &wv[lo], hi - lo + 1, vals[std::max(0, bi - 1)],
                                vals[std::min(h - 1, bi + 1)]);
      out.value.at<float>(y, x) = static_cast<float>(refined);
      double runner = std::numeric_limits<double>::infinity();
      for (int i = 0; i < h; ++i)
        if (i < lo || i > hi) runner = std::min(runner, wv[i]);
      const double conf = std::isfinite(runner) && runner > 0 ? 1.0 - wv[bi] / runner : 0.0;
      out.confidence.at<float>(y, x) = static_cast<float>(std::clamp(conf, 0.0, 1.0));
    }
  }
  out.allfocus = best_f;
  timing["refine_s"] = std::chrono::duration<double>(clock::now() - t2).count();
  timing["total_s"] = std::chrono::duration<double>(clock::now() - t0).count();
  out.report["hypotheses"] = {{"coarse", coarse.size()}, {"fine_added", added}, {"used", h},
                              {"range", {s.value_min, s.value_max}}, {"coarse_step", s.coarse_step},
                              {"fine_step", s.fine_step},
                              {"why", "only the scene's range is sampled; fine steps only where pixels chose"}};
  out.report["window_px"] = s.window_px;
  out.report["sigma"] = {s.sigma1, s.sigma2};
  out.report["timing"] = timing;
  out.report["memory_bytes_per_pixel"] = 4.0 * (h + 6);
  if (progress) progress(1.0);
  return out;
}

}  // namespace psfcam::pipeline::coded
