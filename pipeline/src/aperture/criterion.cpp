#include "psfcam/pipeline/coded/criterion.hpp"

#include <cmath>
#include <map>
#include <stdexcept>

#include "psfcam/optics/aperture.hpp"

namespace psfcam::pipeline::coded {

NoiseModel noise_model_from_string(const std::string& name) {
  if (name == "same_sigma" || name == "same") return NoiseModel::kSameSigma;
  if (name == "shot") return NoiseModel::kShot;
  if (name == "read") return NoiseModel::kRead;
  throw std::invalid_argument("unknown noise model '" + name + "' (expected same_sigma, shot or read)");
}

std::string to_string(NoiseModel model) {
  switch (model) {
    case NoiseModel::kSameSigma:
      return "same_sigma";
    case NoiseModel::kShot:
      return "shot";
    case NoiseModel::kRead:
      return "read";
  }
  return "same_sigma";
}

LightModel lcos_light_model() { return LightModel{0.92, 221.0}; }

cv::Mat effective_transmittance(const cv::Mat& t, const LightModel& light) {
  if (light.contrast <= 0.0) {
    if (light.fill_factor == 1.0) return t;
    return t * light.fill_factor;
  }
  return optics::lcos_effective_transmittance(t, light.fill_factor, light.contrast);
}

double effective_sigma(double sigma, double light_fraction, NoiseModel model) {
  switch (model) {
    case NoiseModel::kSameSigma:
      return sigma;
    case NoiseModel::kShot:
      return sigma / std::sqrt(light_fraction);
    case NoiseModel::kRead:
      return sigma / light_fraction;
  }
  return sigma;
}

namespace {

nlohmann::json light_json(const LightModel& l) {
  if (l.contrast <= 0.0) return {{"device", "photomask"}, {"fill_factor", l.fill_factor}};
  return {{"device", "lcos"}, {"fill_factor", l.fill_factor}, {"contrast", l.contrast}};
}

// Builds the PSF of a pattern at one blur size straight into a wrapped grid: psf = W·P·Wᵀ / sum
// (the same area sampling as pattern_psf, without allocations in the hot loop).
class GridPsf {
 public:
  GridPsf(int grid, int pattern_n, double blur_px) : grid_(grid), n_(pattern_n) {
    cv::Mat w = area_sampling_weights(pattern_n, blur_px);
    w.convertTo(w_, CV_32FC1);
    k_ = w_.rows;
    t_.assign(static_cast<std::size_t>(n_) * k_, 0.0f);
  }
  // Writes into `grid_img` (grid×grid, zeroed by the caller) and returns the PSF sum.
  double render(const cv::Mat& p, cv::Mat& grid_img) {
    // T = P·Wᵀ  (n × k)
    for (int a = 0; a < n_; ++a) {
      const float* prow = p.ptr<float>(a);
      float* trow = &t_[static_cast<std::size_t>(a) * k_];
      for (int j = 0; j < k_; ++j) {
        const float* wj = w_.ptr<float>(j);
        float s = 0.0f;
        for (int b = 0; b < n_; ++b) s += prow[b] * wj[b];
        trow[j] = s;
      }
    }
    const int h = k_ / 2;
    double total = 0.0;
    for (int i = 0; i < k_; ++i) {
      const float* wi = w_.ptr<float>(i);
      float* out = grid_img.ptr<float>(((i - h) % grid_ + grid_) % grid_);
      for (int j = 0; j < k_; ++j) {
        float s = 0.0f;
        for (int a = 0; a < n_; ++a) s += wi[a] * t_[static_cast<std::size_t>(a) * k_ + j];
        out[((j - h) % grid_ + grid_) % grid_] += s;
        total += s;
      }
    }
    return total;
  }

 private:
  int grid_, n_, k_ = 1;
  cv::Mat w_;
  std::vector<float> t_;
};

}  // namespace

nlohmann::json CriterionSettings::to_json() const {
  return {{"criterion", "R (eq 3.15, mean over frequencies)"},
          {"sigma", sigma},
          {"blur_px", blur_px},
          {"grid", grid},
          {"prior", {{"scale", prior.scale}, {"alpha", prior.alpha}}},
          {"noise_model", to_string(noise)},
          {"light_model", light_json(light)}};
}

nlohmann::json PairSettings::to_json() const {
  return {{"criterion", "R = min M (eq 4.8-4.9)"},
          {"sigma", sigma},
          {"blur_px", blur_px},
          {"grid", grid},
          {"prior", {{"scale", prior.scale}, {"alpha", prior.alpha}}},
          {"noise_model", to_string(noise)},
          {"light_model", light_json(light)},
          {"hypotheses_c", {c_min, c_max, c_step}}};
}

// ---------------------------------------------------------------- ApertureCriterion (eq 3.15)

struct ApertureCriterion::Work {
  RealFft2 fft;
  cv::Mat inv_a, weights, grid_img, spec;
  std::map<int, std::unique_ptr<GridPsf>> psf_by_n;
  explicit Work(int grid) : fft(grid, grid, 1) {}
  GridPsf& psf(int n, double blur, int grid) {
    auto& slot = psf_by_n[n];
    if (!slot) slot = std::make_unique<GridPsf>(grid, n, blur);
    return *slot;
  }
};

ApertureCriterion::ApertureCriterion(const CriterionSettings& s)
    : settings_(s), work_(std::make_unique<Work>(s.grid)) {
  work_->inv_a = inverse_prior(s.grid, s.grid, s.prior);
  work_->weights = half_spectrum_weights(s.grid, s.grid);
  work_->grid_img = cv::Mat(s.grid, s.grid, CV_32FC1);
}

ApertureCriterion::~ApertureCriterion() = default;

double ApertureCriterion::deblur_error(const cv::Mat& transmittance) {
  const cv::Mat t = effective_transmittance(transmittance, settings_.light);
  const double light = cv::mean(t)[0];
  const double se = effective_sigma(settings_.sigma, light, settings_.noise);
  const double se2 = se * se;
  Work& w = *work_;
  w.grid_img.setTo(0.0f);
  const double total = w.psf(t.rows, settings_.blur_px, settings_.grid).render(t, w.grid_img);
  w.fft.forward(w.grid_img, w.spec);
  // forward() divides by sqrt(N); the OTF wants the plain DFT of a unit-sum PSF.
  const double scale2 = static_cast<double>(settings_.grid) * settings_.grid / (total * total);
  double sum = 0.0;
  for (int y = 0; y < w.spec.rows; ++y) {
    const cv::Vec2f* k = w.spec.ptr<cv::Vec2f>(y);
    const float* ia = w.inv_a.ptr<float>(y);
    const float* wt = w.weights.ptr<float>(y);
    for (int x = 0; x < w.spec.cols; ++x) {
      const double k2 = (double(k[x][0]) * k[x][0] + double(k[x][1]) * k[x][1]) * scale2;
      sum += wt[x] * se2 / (k2 + se2 * ia[x]);  // eq 3.15 term
    }
  }
  return sum / (static_cast<double>(settings_.grid) * settings_.grid);
}

std::vector<double> ApertureCriterion::power_spectrum_slice(const cv::Mat& transmittance) {
  const cv::Mat t = effective_transmittance(transmittance, settings_.light);
  Work& w = *work_;
  w.grid_img.setTo(0.0f);
  const double total = w.psf(t.rows, settings_.blur_px, settings_.grid).render(t, w.grid_img);
  w.fft.forward(w.grid_img, w.spec);
  const double scale2 = static_cast<double>(settings_.grid) * settings_.grid / (total * total);
  std::vector<double> out;
  for (int x = 0; x < w.spec.cols; ++x) {
    const cv::Vec2f k = w.spec.at<cv::Vec2f>(0, x);
    out.push_back((double(k[0]) * k[0] + double(k[1]) * k[1]) * scale2);
  }
  return out;
}

// ---------------------------------------------------------------- PairCriterion (eq 4.8-4.9)

struct PairCriterion::Work {
  RealFft2 fft;
  cv::Mat inv_a, weights, grid_img;
  std::vector<double> blurs;  // index 0 = d*, then c·d*
  std::vector<double> cs;
  std::map<int, std::vector<std::unique_ptr<GridPsf>>> psf_by_n;
  std::vector<cv::Mat> k1, k2;  // OTFs per blur (unit-sum PSF, plain DFT)
  explicit Work(int grid) : fft(grid, grid, 1) {}
};

PairCriterion::PairCriterion(const PairSettings& s) : settings_(s), work_(std::make_unique<Work>(s.grid)) {
  if (!(s.c_step > 0) || s.c_max < s.c_min) throw std::invalid_argument("PairSettings: bad c range");
  work_->inv_a = inverse_prior(s.grid, s.grid, s.prior);
  work_->weights = half_spectrum_weights(s.grid, s.grid);
  work_->grid_img = cv::Mat(s.grid, s.grid, CV_32FC1);
  work_->blurs.push_back(s.blur_px);
  const int steps = static_cast<int>(std::floor((s.c_max - s.c_min) / s.c_step + 1e-6));
  for (int i = 0; i <= steps; ++i) {
    const double c = s.c_min + i * s.c_step;
    if (std::abs(c - 1.0) < 1e-9) continue;
    work_->cs.push_back(c);
    work_->blurs.push_back(c * s.blur_px);
  }
}

PairCriterion::~PairCriterion() = default;

double pair_m(const cv::Mat& k1d, const cv::Mat& k2d, const cv::Mat& k1s, const cv::Mat& k2s,
              const cv::Mat& inv_a, const cv::Mat& weights, double s1, double s2, double sigma) {
  const double s1s = s1 * s1, s2s = s2 * s2;
  double sum = 0.0;
  for (int y = 0; y < k1d.rows; ++y) {
    const cv::Vec2f* a = k1d.ptr<cv::Vec2f>(y);
    const cv::Vec2f* b = k2d.ptr<cv::Vec2f>(y);
    const cv::Vec2f* as = k1s.ptr<cv::Vec2f>(y);
    const cv::Vec2f* bs = k2s.ptr<cv::Vec2f>(y);
    const float* ia = inv_a.ptr<float>(y);
    const float* wt = weights.ptr<float>(y);
    for (int x = 0; x < k1d.cols; ++x) {
      if (ia[x] == 0.0f) continue;  // DC: every unit-sum PSF agrees there
      // D = K1ᵈ·K2^{d*} − K2ᵈ·K1^{d*}
      const double dr = (a[x][0] * bs[x][0] - a[x][1] * bs[x][1]) - (b[x][0] * as[x][0] - b[x][1] * as[x][1]);
      const double di = (a[x][0] * bs[x][1] + a[x][1] * bs[x][0]) - (b[x][0] * as[x][1] + b[x][1] * as[x][0]);
      const double k1 = double(a[x][0]) * a[x][0] + double(a[x][1]) * a[x][1];
      const double k2 = double(b[x][0]) * b[x][0] + double(b[x][1]) * b[x][1];
      const double A = 1.0 / ia[x];
      sum += wt[x] * A * (dr * dr + di * di) / (s2s * k1 + s1s * k2 + s1s * s2s * ia[x]);
    }
  }
  const double n = static_cast<double>(inv_a.rows) * (2 * (inv_a.cols - 1));
  return sigma * std::sqrt(sum / n);
}

PairCurve PairCriterion::curve(const cv::Mat& t1_in, const cv::Mat& t2_in) {
  Work& w = *work_;
  const cv::Mat t1 = effective_transmittance(t1_in, settings_.light);
  const cv::Mat t2 = effective_transmittance(t2_in, settings_.light);
  PairCurve out;
  out.sigma1 = effective_sigma(settings_.sigma, cv::mean(t1)[0], settings_.noise);
  out.sigma2 = effective_sigma(settings_.sigma, cv::mean(t2)[0], settings_.noise);
  auto otfs = [&](const cv::Mat& t, std::vector<cv::Mat>& ks) {
    auto& psfs = w.psf_by_n[t.rows];
    if (psfs.empty())
      for (double b : w.blurs) psfs.push_back(std::make_unique<GridPsf>(settings_.grid, t.rows, b));
    ks.resize(w.blurs.size());
    const double n = static_cast<double>(settings_.grid) * settings_.grid;
    for (std::size_t i = 0; i < w.blurs.size(); ++i) {
      w.grid_img.setTo(0.0f);
      const double total = psfs[i]->render(t, w.grid_img);
      w.fft.forward(w.grid_img, ks[i]);
      ks[i] *= std::sqrt(n) / total;
    }
  };
  otfs(t1, w.k1);
  otfs(t2, w.k2);
  out.c = w.cs;
  out.score = 1e300;
  for (std::size_t i = 1; i < w.blurs.size(); ++i) {
    const double m = pair_m(w.k1[i], w.k2[i], w.k1[0], w.k2[0], w.inv_a, w.weights, out.sigma1, out.sigma2,
                            settings_.sigma);
    out.m.push_back(m);
    out.score = std::min(out.score, m);
  }
  return out;
}

double PairCriterion::score(const cv::Mat& t1, const cv::Mat& t2) { return curve(t1, t2).score; }

PairCurve PairCriterion::gaussian_curve(double std1_px, double ratio, double light1, double light2) {
  Work& w = *work_;
  PairCurve out;
  out.sigma1 = effective_sigma(settings_.sigma, light1, settings_.noise);
  out.sigma2 = effective_sigma(settings_.sigma, light2, settings_.noise);
  const int g = settings_.grid;
  auto otf = [&](double s) {
    cv::Mat k(g, g / 2 + 1, CV_32FC2);
    for (int y = 0; y < g; ++y) {
      const double fy = (y <= g / 2 ? y : y - g) / double(g);
      for (int x = 0; x < g / 2 + 1; ++x) {
        const double fx = x / double(g);
        k.at<cv::Vec2f>(y, x) = {
            static_cast<float>(std::exp(-2.0 * M_PI * M_PI * s * s * (fx * fx + fy * fy))), 0.0f};
      }
    }
    return k;
  };
  const double scale0 = settings_.blur_px;
  const cv::Mat k1s = otf(std1_px), k2s = otf(std1_px / ratio);
  out.c = w.cs;
  out.score = 1e300;
  for (std::size_t i = 1; i < w.blurs.size(); ++i) {
    const double c = w.blurs[i] / scale0;
    const double m = pair_m(otf(c * std1_px), otf(c * std1_px / ratio), k1s, k2s, w.inv_a, w.weights,
                            out.sigma1, out.sigma2, settings_.sigma);
    out.m.push_back(m);
    out.score = std::min(out.score, m);
  }
  return out;
}

}  // namespace psfcam::pipeline::coded
