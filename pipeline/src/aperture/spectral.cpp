#include "psfcam/pipeline/coded/spectral.hpp"

#include <fftw3.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <opencv2/core/hal/intrin.hpp>
#include <stdexcept>
#include <string>
#include <vector>

#include "psfcam/optics/psf.hpp"
#include "psfcam/pipeline/allocator.hpp"

namespace psfcam::pipeline::coded {
namespace {

// FFTW's planner is not thread-safe; executing distinct plans concurrently is.
std::mutex& planner_mutex() {
  static std::mutex m;
  return m;
}

void init_fftw_threads() {
  static std::once_flag once;
  std::call_once(once, [] { fftwf_init_threads(); });
}

// The file measured plans persist in: PSFCAM_FFTW_WISDOM when set (set and empty: none), else
// fftw-wisdom in the user's cache folder ($XDG_CACHE_HOME/psfcam, or ~/.cache/psfcam, made 0700
// when missing), else none. Measuring a size's plans costs about a second on the first run; every
// later run of that size, in any process, plans instantly. Called with the planner mutex held.
const std::string& wisdom_file() {
  static const std::string path = []() -> std::string {
    if (const char* env = std::getenv("PSFCAM_FFTW_WISDOM")) return env;
    std::string dir;
    if (const char* xdg = std::getenv("XDG_CACHE_HOME"); xdg && *xdg == '/')
      dir = std::string(xdg) + "/psfcam";
    else if (const char* home = std::getenv("HOME"); home && *home == '/')
      dir = std::string(home) + "/.cache/psfcam";
    if (dir.empty()) return "";
    std::error_code ec;
    std::filesystem::create_directories(dir, ec);
    if (ec || !std::filesystem::is_directory(dir, ec)) return "";
    std::filesystem::permissions(dir, std::filesystem::perms::owner_all,
                                 std::filesystem::perm_options::replace, ec);
    return dir + "/fftw-wisdom";
  }();
  return path;
}

void import_wisdom_once() {
  static bool done = false;
  if (done) return;
  done = true;
  if (!wisdom_file().empty()) fftwf_import_wisdom_from_filename(wisdom_file().c_str());
}

void export_wisdom() {
  if (wisdom_file().empty()) return;
  // write-then-rename: a process reading the file never sees half of it
  const std::string tmp = wisdom_file() + ".tmp." + std::to_string(::getpid());
  if (fftwf_export_wisdom_to_filename(tmp.c_str()) && std::rename(tmp.c_str(), wisdom_file().c_str()) == 0)
    return;
  std::remove(tmp.c_str());
}

bool same_alignment(const void* a, const void* b) {
  return fftwf_alignment_of(static_cast<float*>(const_cast<void*>(a))) ==
         fftwf_alignment_of(static_cast<float*>(const_cast<void*>(b)));
}

}  // namespace

struct RealFft2::Plans {
  float* real = nullptr;
  fftwf_complex* spec = nullptr;
  fftwf_plan fwd = nullptr;
  fftwf_plan inv = nullptr;
  ~Plans() {
    std::lock_guard<std::mutex> lock(planner_mutex());
    if (fwd) fftwf_destroy_plan(fwd);
    if (inv) fftwf_destroy_plan(inv);
    fftwf_free(real);
    fftwf_free(spec);
  }
};

RealFft2::RealFft2(int rows, int cols, int threads, FftPlanning planning)
    : rows_(rows), cols_(cols), threads_(std::max(1, threads)), plans_(new Plans) {
  if (rows < 1 || cols < 1) throw std::invalid_argument("RealFft2: empty size");
  if (planning == FftPlanning::kEstimate)
    threads_ = static_cast<int>(
        std::clamp<long>(static_cast<long>(rows) * cols / kMinFftPixelsPerThread, 1, threads_));
  init_fftw_threads();
  const std::size_t n_real = static_cast<std::size_t>(rows) * cols;
  const std::size_t n_spec = static_cast<std::size_t>(rows) * (cols / 2 + 1);
  plans_->real = fftwf_alloc_real(n_real);
  plans_->spec = fftwf_alloc_complex(n_spec);
  std::lock_guard<std::mutex> lock(planner_mutex());
  fftwf_plan_with_nthreads(threads_);
  if (planning == FftPlanning::kEstimate) {
    // planning in microseconds; sizes are padded to FFT-friendly ones by callers
    plans_->fwd = fftwf_plan_dft_r2c_2d(rows, cols, plans_->real, plans_->spec, FFTW_ESTIMATE);
    plans_->inv = fftwf_plan_dft_c2r_2d(rows, cols, plans_->spec, plans_->real, FFTW_ESTIMATE);
  } else {
    import_wisdom_once();
    // Known sizes come straight from wisdom; only a new size pays for measuring (which scribbles
    // over the buffers: they hold nothing yet).
    plans_->fwd =
        fftwf_plan_dft_r2c_2d(rows, cols, plans_->real, plans_->spec, FFTW_MEASURE | FFTW_WISDOM_ONLY);
    plans_->inv =
        fftwf_plan_dft_c2r_2d(rows, cols, plans_->spec, plans_->real, FFTW_MEASURE | FFTW_WISDOM_ONLY);
    if (!plans_->fwd || !plans_->inv) {
      if (!plans_->fwd)
        plans_->fwd = fftwf_plan_dft_r2c_2d(rows, cols, plans_->real, plans_->spec, FFTW_MEASURE);
      if (!plans_->inv)
        plans_->inv = fftwf_plan_dft_c2r_2d(rows, cols, plans_->spec, plans_->real, FFTW_MEASURE);
      export_wisdom();
    }
  }
  fftwf_plan_with_nthreads(1);
  if (!plans_->fwd || !plans_->inv) throw std::runtime_error("RealFft2: FFTW could not plan the transform");
}

RealFft2::~RealFft2() = default;

void RealFft2::forward(const cv::Mat& image, cv::Mat& spectrum) {
  CV_Assert(image.type() == CV_32FC1 && image.rows == rows_ && image.cols == cols_);
  const float scale = 1.0f / std::sqrt(static_cast<float>(rows_) * cols_);
  if (&image != &spectrum && image.isContinuous() && same_alignment(image.data, plans_->real)) {
    // straight from the caller's image into the caller's spectrum: the plan's own buffers stay
    // untouched (no copies, no first-touch page faults on them)
    spectrum.create(rows_, spectrum_cols(), CV_32FC2);
    if (spectrum.isContinuous() && same_alignment(spectrum.data, plans_->spec)) {
      fftwf_execute_dft_r2c(plans_->fwd, const_cast<float*>(image.ptr<float>()),
                            reinterpret_cast<fftwf_complex*>(spectrum.ptr<float>()));
      for (int y = 0; y < rows_; ++y) {
        float* dst = spectrum.ptr<float>(y);
        for (int i = 0; i < spectrum_cols() * 2; ++i) dst[i] *= scale;
      }
      return;
    }
  }
  for (int y = 0; y < rows_; ++y)
    std::memcpy(plans_->real + static_cast<std::size_t>(y) * cols_, image.ptr<float>(y),
                sizeof(float) * cols_);
  fftwf_execute(plans_->fwd);
  spectrum.create(rows_, spectrum_cols(), CV_32FC2);
  const float* src = reinterpret_cast<const float*>(plans_->spec);
  for (int y = 0; y < rows_; ++y) {
    float* dst = spectrum.ptr<float>(y);
    const float* s = src + static_cast<std::size_t>(y) * spectrum_cols() * 2;
    for (int i = 0; i < spectrum_cols() * 2; ++i) dst[i] = s[i] * scale;
  }
}

void RealFft2::inverse(const cv::Mat& spectrum, cv::Mat& image) {
  CV_Assert(spectrum.type() == CV_32FC2 && spectrum.rows == rows_ && spectrum.cols == spectrum_cols());
  float* dst = reinterpret_cast<float*>(plans_->spec);
  for (int y = 0; y < rows_; ++y)
    std::memcpy(dst + static_cast<std::size_t>(y) * spectrum_cols() * 2, spectrum.ptr<float>(y),
                sizeof(float) * 2 * spectrum_cols());
  fftwf_execute(plans_->inv);  // c2r destroys its input: it is our private buffer
  image.create(rows_, cols_, CV_32FC1);
  const float scale = 1.0f / std::sqrt(static_cast<float>(rows_) * cols_);
  for (int y = 0; y < rows_; ++y) {
    float* out = image.ptr<float>(y);
    const float* s = plans_->real + static_cast<std::size_t>(y) * cols_;
    for (int x = 0; x < cols_; ++x) out[x] = s[x] * scale;
  }
}

void RealFft2::forward_unnormalised(const cv::Mat& image, cv::Mat& spectrum) {
  CV_Assert(image.type() == CV_32FC1 && image.rows == rows_ && image.cols == cols_ && image.isContinuous());
  CV_Assert(spectrum.type() == CV_32FC2 && spectrum.rows == rows_ && spectrum.cols == spectrum_cols() &&
            spectrum.isContinuous());
  CV_Assert(same_alignment(image.data, plans_->real) && same_alignment(spectrum.data, plans_->spec));
  // out-of-place r2c leaves its input alone (FFTW_PRESERVE_INPUT is its default)
  fftwf_execute_dft_r2c(plans_->fwd, const_cast<float*>(image.ptr<float>()),
                        reinterpret_cast<fftwf_complex*>(spectrum.ptr<float>()));
}

void RealFft2::inverse_unnormalised(cv::Mat& spectrum, cv::Mat& image) {
  CV_Assert(spectrum.type() == CV_32FC2 && spectrum.rows == rows_ && spectrum.cols == spectrum_cols() &&
            spectrum.isContinuous());
  CV_Assert(image.type() == CV_32FC1 && image.rows == rows_ && image.cols == cols_ && image.isContinuous());
  CV_Assert(same_alignment(image.data, plans_->real) && same_alignment(spectrum.data, plans_->spec));
  fftwf_execute_dft_c2r(plans_->inv, reinterpret_cast<fftwf_complex*>(spectrum.ptr<float>()),
                        image.ptr<float>());
}

int fft_friendly_size(int n) {
  for (int m = std::max(16, (n + 15) / 16 * 16);; m += 16) {
    int r = m;
    for (int p : {2, 3, 5, 7})
      while (r % p == 0) r /= p;
    if (r == 1) return m;
  }
}

DirectOtf::DirectOtf(int rows, int cols) : rows_(rows), cols_(cols) {
  if (rows < 1 || cols < 1) throw std::invalid_argument("DirectOtf: empty size");
  auto table = [](int n, std::vector<float>& c, std::vector<float>& s) {
    c.resize(n);
    s.resize(n);
    for (int m = 0; m < n; ++m) {
      const double a = 2.0 * CV_PI * m / n;
      c[m] = static_cast<float>(std::cos(a));
      s[m] = static_cast<float>(std::sin(a));
    }
  };
  table(rows, row_cos_, row_sin_);
  table(cols, col_cos_, col_sin_);
}

void DirectOtf::transform_columns(const cv::Mat& psf, cv::Mat& columns) const {
  CV_Assert(psf.type() == CV_32FC1 && psf.rows % 2 == 1 && psf.cols % 2 == 1);
  const int hy = psf.rows / 2, hx = psf.cols / 2, hc = spectrum_cols();
  // Entry 0: the centre kernel row transformed along x; then for each dy = 1 … hy the sum (entry
  // 2dy−1) and difference (entry 2dy) of the transforms of kernel rows hy+dy and hy−dy, which is
  // what row_pair() needs to share one twiddle between them. Entry j is stored as rows 2j (real) and
  // 2j+1 (imaginary).
  cv::Mat g(psf.rows, hc, CV_64FC2);
  for (int y = 0; y < psf.rows; ++y) {
    const float* p = psf.ptr<float>(y);
    double* o = g.ptr<double>(y);
    for (int v = 0; v < hc; ++v) {
      // psf(hx+dx)·e^{−iθ} + psf(hx−dx)·e^{iθ} = (a+b)·cos θ − i·(a−b)·sin θ, θ = 2π·v·dx/cols
      double re = p[hx], im = 0.0;
      for (int dx = 1; dx <= hx; ++dx) {
        const int m = static_cast<int>((static_cast<long>(v) * dx) % cols_);
        const double a = p[hx + dx], b = p[hx - dx];
        re += (a + b) * col_cos_[m];
        im -= (a - b) * col_sin_[m];
      }
      o[2 * v] = re;
      o[2 * v + 1] = im;
    }
  }
  // split real and imaginary rows, so row_pair() runs on plain float arrays
  columns.create(2 * (2 * hy + 1), hc, CV_32FC1);
  auto store = [&](int j, const double* src) {
    float* re = columns.ptr<float>(2 * j);
    float* im = columns.ptr<float>(2 * j + 1);
    for (int v = 0; v < hc; ++v)
      re[v] = static_cast<float>(src[2 * v]), im[v] = static_cast<float>(src[2 * v + 1]);
  };
  store(0, g.ptr<double>(hy));
  std::vector<double> sum(2 * hc), diff(2 * hc);
  for (int dy = 1; dy <= hy; ++dy) {
    const double* p = g.ptr<double>(hy + dy);
    const double* m = g.ptr<double>(hy - dy);
    for (int i = 0; i < 2 * hc; ++i) sum[i] = p[i] + m[i], diff[i] = p[i] - m[i];
    store(2 * dy - 1, sum.data());
    store(2 * dy, diff.data());
  }
}

void DirectOtf::row_pair(const cv::Mat& columns, int u, float* re, float* im, float* re_mirror,
                         float* im_mirror) const {
  const int hc = spectrum_cols(), hy = columns.rows / 4;
  // cos φ, sin φ for φ = 2π·u·dy/rows, dy = 1 … hy
  thread_local std::vector<float> twiddle;
  twiddle.resize(2 * static_cast<std::size_t>(hy));
  for (int dy = 1; dy <= hy; ++dy) {
    const int m = static_cast<int>((static_cast<long>(u) * dy) % rows_);
    twiddle[2 * dy - 2] = row_cos_[m];
    twiddle[2 * dy - 1] = row_sin_[m];
  }
  auto plane = [&](int j) { return columns.ptr<float>(j); };
  // e^{∓iφ}·G₊ + e^{±iφ}·G₋ = cos φ·(G₊+G₋) ∓ i·sin φ·(G₊−G₋): C sums the first terms, D the sines.
  // Both rows: K(u) = (C_re + D_im) + i·(C_im − D_re), K(−u) = (C_re − D_im) + i·(C_im + D_re).
  auto store = [&](int v, float cr, float ci, float dr, float di) {
    re[v] = cr + di, im[v] = ci - dr, re_mirror[v] = cr - di, im_mirror[v] = ci + dr;
  };
  int v = 0;
#if CV_SIMD128
  // Eight bins at a time, the eight sums held in registers over every dy (OpenCV's universal
  // intrinsics: SSE2 here, NEON on AArch64).
  for (; v + 8 <= hc; v += 8) {
    cv::v_float32x4 cr[2] = {cv::v_load(plane(0) + v), cv::v_load(plane(0) + v + 4)};
    cv::v_float32x4 ci[2] = {cv::v_load(plane(1) + v), cv::v_load(plane(1) + v + 4)};
    cv::v_float32x4 dr[2] = {cv::v_setzero_f32(), cv::v_setzero_f32()};
    cv::v_float32x4 di[2] = {cv::v_setzero_f32(), cv::v_setzero_f32()};
    for (int dy = 1; dy <= hy; ++dy) {
      const cv::v_float32x4 c = cv::v_setall_f32(twiddle[2 * dy - 2]),
                            s = cv::v_setall_f32(twiddle[2 * dy - 1]);
      const float* sum_re = plane(4 * dy - 2) + v;
      const float* sum_im = plane(4 * dy - 1) + v;
      const float* diff_re = plane(4 * dy) + v;
      const float* diff_im = plane(4 * dy + 1) + v;
      for (int h = 0; h < 2; ++h) {
        cr[h] = cr[h] + c * cv::v_load(sum_re + 4 * h);
        ci[h] = ci[h] + c * cv::v_load(sum_im + 4 * h);
        dr[h] = dr[h] + s * cv::v_load(diff_re + 4 * h);
        di[h] = di[h] + s * cv::v_load(diff_im + 4 * h);
      }
    }
    for (int h = 0; h < 2; ++h) {
      const int o = v + 4 * h;
      cv::v_store(re + o, cr[h] + di[h]);
      cv::v_store(im + o, ci[h] - dr[h]);
      cv::v_store(re_mirror + o, cr[h] - di[h]);
      cv::v_store(im_mirror + o, ci[h] + dr[h]);
    }
  }
#endif
  for (; v < hc; ++v) {
    float cr = plane(0)[v], ci = plane(1)[v], dr = 0.0f, di = 0.0f;
    for (int dy = 1; dy <= hy; ++dy) {
      const float c = twiddle[2 * dy - 2], s = twiddle[2 * dy - 1];
      cr += c * plane(4 * dy - 2)[v];
      ci += c * plane(4 * dy - 1)[v];
      dr += s * plane(4 * dy)[v];
      di += s * plane(4 * dy + 1)[v];
    }
    store(v, cr, ci, dr, di);
  }
}

cv::Mat DirectOtf::otf(const cv::Mat& psf) const {
  const int hc = spectrum_cols();
  cv::Mat columns, k(rows_, hc, CV_32FC2);
  std::vector<float> buffer(4 * static_cast<std::size_t>(hc));
  float* row_re[2] = {buffer.data(), buffer.data() + 2 * hc};
  transform_columns(psf, columns);
  for (int u = 0; u <= rows_ / 2; ++u) {
    row_pair(columns, u, row_re[0], row_re[0] + hc, row_re[1], row_re[1] + hc);
    const int rows[2] = {u, mirror_row(u)};
    for (int j = 0; j < (rows[1] != u ? 2 : 1); ++j) {
      float* o = k.ptr<float>(rows[j]);
      for (int v = 0; v < hc; ++v) o[2 * v] = row_re[j][v], o[2 * v + 1] = row_re[j][hc + v];
    }
  }
  return k;
}

// The image-buffer pool (allocator.hpp) already maps large blocks 2 MB-aligned with huge-page
// advice; the coded pipelines' work areas come from it too, and are kept for reuse when freed.
cv::MatAllocator* large_buffer_allocator() { return image_buffer_allocator(); }

cv::Mat large_mat(int rows, int cols, int type) {
  cv::Mat m;
  m.allocator = large_buffer_allocator();
  m.create(rows, cols, type);
  return m;
}

cv::Mat area_sampling_weights(int grid_n, double blur_px) {
  const double b = std::abs(blur_px);
  const int h = std::max(0, static_cast<int>(std::ceil(b / 2.0 - 0.5)));
  const int k = 2 * h + 1;
  cv::Mat w(k, grid_n, CV_64FC1, cv::Scalar(0.0));
  if (b < 1e-9) {
    w.row(h).setTo(1.0 / grid_n);
    return w;
  }
  const double cell = b / grid_n;
  for (int i = 0; i < k; ++i) {
    const double p0 = (i - h) - 0.5, p1 = (i - h) + 0.5;
    for (int a = 0; a < grid_n; ++a) {
      // Behind the focal plane (b > 0) the pattern appears rotated 180°: reverse the cells.
      const int src = blur_px > 0 ? grid_n - 1 - a : a;
      const double c0 = -b / 2.0 + a * cell, c1 = c0 + cell;
      const double overlap = std::min(p1, c1) - std::max(p0, c0);
      if (overlap > 0) w.at<double>(i, src) = overlap;
    }
  }
  return w;
}

cv::Mat pattern_psf(const cv::Mat& transmittance, double blur_px) {
  CV_Assert(transmittance.type() == CV_32FC1 && transmittance.rows == transmittance.cols);
  return optics::aperture_psf(transmittance, blur_px);
}

cv::Mat psf_to_otf(const cv::Mat& psf, RealFft2& fft) {
  CV_Assert(psf.type() == CV_32FC1 && psf.rows % 2 == 1 && psf.cols % 2 == 1);
  const int rows = fft.rows(), cols = fft.cols();
  cv::Mat grid(rows, cols, CV_32FC1, cv::Scalar(0.0f));
  const int hy = psf.rows / 2, hx = psf.cols / 2;
  for (int y = 0; y < psf.rows; ++y) {
    const int gy = ((y - hy) % rows + rows) % rows;
    for (int x = 0; x < psf.cols; ++x) {
      const int gx = ((x - hx) % cols + cols) % cols;
      grid.at<float>(gy, gx) += psf.at<float>(y, x);  // += : kernels larger than the grid wrap
    }
  }
  cv::Mat otf;
  fft.forward(grid, otf);
  otf *= std::sqrt(static_cast<double>(rows) * cols);  // undo the per-pixel normalisation
  return otf;
}

cv::Mat inverse_prior(int rows, int cols, const NaturalImagePrior& prior) {
  const int hc = cols / 2 + 1;
  cv::Mat inv = large_mat(rows, hc, CV_32FC1);
  for (int y = 0; y < rows; ++y) {
    const double fy = (y <= rows / 2 ? y : y - rows) / static_cast<double>(rows);
    float* out = inv.ptr<float>(y);
    for (int x = 0; x < hc; ++x) {
      const double fx = x / static_cast<double>(cols);
      // |ξ|^α from |ξ|²: no square root, and no pow at all for the default α = 2
      const double r2 = fx * fx + fy * fy;
      const double p = prior.alpha == 2.0 ? r2 : std::pow(r2, prior.alpha / 2);
      out[x] = r2 == 0.0 ? 0.0f : static_cast<float>(p / prior.scale);
    }
  }
  return inv;
}

cv::Mat half_spectrum_weights(int rows, int cols) {
  const int hc = cols / 2 + 1;
  cv::Mat w(rows, hc, CV_32FC1, cv::Scalar(2.0f));
  w.col(0).setTo(1.0f);
  if (cols % 2 == 0) w.col(hc - 1).setTo(1.0f);
  return w;
}

}  // namespace psfcam::pipeline::coded
