#include "psfcam/pipeline/box_filter.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <opencv2/core/hal/intrin.hpp>
#include <opencv2/imgproc.hpp>
#include <vector>

namespace psfcam::pipeline {
namespace {

constexpr int kRowsAtOnce = 4;  // independent running row sums in flight
constexpr int kTile = 128;      // columns per tile: a tile's ring of row sums stays in cache
constexpr int kMaxTerms = 4;

using Kind = BoxTerm::Kind;

// Where a term's window rows come from: the rows and columns reflect at `whole`, of which the
// term's image starts at `ofs` (a submatrix's parent for values and squares; the image itself for
// products and differences, which OpenCV would box-filter as a fresh image).
struct Source {
  Kind kind = Kind::value;
  const uchar* a = nullptr;
  const uchar* b = nullptr;
  std::size_t step_a = 0, step_b = 0;
  cv::Size whole;
  cv::Point ofs;
};

Source source_of(const BoxTerm& t) {
  Source s;
  s.kind = t.kind;
  s.step_a = t.a->step[0];
  if (t.kind == Kind::value || t.kind == Kind::square) {
    t.a->locateROI(s.whole, s.ofs);
    s.a = t.a->data - static_cast<std::ptrdiff_t>(s.ofs.y) * static_cast<std::ptrdiff_t>(s.step_a) -
          static_cast<std::ptrdiff_t>(s.ofs.x) * static_cast<std::ptrdiff_t>(sizeof(float));
  } else {
    s.whole = t.a->size();
    s.a = t.a->data;
    s.b = t.b->data;
    s.step_b = t.b->step[0];
  }
  return s;
}

const float* row_of(const uchar* base, std::size_t step, int row) {
  return reinterpret_cast<const float*>(base +
                                        static_cast<std::ptrdiff_t>(row) * static_cast<std::ptrdiff_t>(step));
}

// Terms jb … je − 1 of window row r (before squaring): term j is the quantity at column
// ofs.x − half + j of row ofs.y − half + r, both reflected at the whole image's edges. Values
// away from the edges are read where they are; anything else is written to `out`.
const float* terms_of(const Source& s, int half, int r, int jb, int je, float* out) {
  const int row = cv::borderInterpolate(s.ofs.y - half + r, s.whole.height, cv::BORDER_REFLECT);
  const float* a = row_of(s.a, s.step_a, row);
  const float* b = s.b ? row_of(s.b, s.step_b, row) : nullptr;
  const int x0 = s.ofs.x - half;
  const bool plain = s.kind == Kind::value || s.kind == Kind::square;
  if (plain && x0 + jb >= 0 && x0 + je <= s.whole.width) return a + (x0 + jb);
  const auto at = [&](int j) {
    const int x = cv::borderInterpolate(x0 + j, s.whole.width, cv::BORDER_REFLECT);
    if (s.kind == Kind::product) return a[x] * b[x];
    if (s.kind == Kind::abs_difference) return std::abs(a[x] - b[x]);
    if (s.kind == Kind::abs_sum) return std::abs(a[x]) + std::abs(b[x]);
    return a[x];
  };
  const int lo = std::clamp(-x0, jb, je), hi = std::clamp(s.whole.width - x0, lo, je);
  for (int j = jb; j < lo; ++j) out[j - jb] = at(j);
  if (s.kind == Kind::product) {
    for (int j = lo; j < hi; ++j) out[j - jb] = a[x0 + j] * b[x0 + j];
  } else if (s.kind == Kind::abs_difference) {
    for (int j = lo; j < hi; ++j) out[j - jb] = std::abs(a[x0 + j] - b[x0 + j]);
  } else if (s.kind == Kind::abs_sum) {
    for (int j = lo; j < hi; ++j) out[j - jb] = std::abs(a[x0 + j]) + std::abs(b[x0 + j]);
  } else if (hi > lo) {
    std::memcpy(out + (lo - jb), a + (x0 + lo), static_cast<std::size_t>(hi - lo) * sizeof(float));
  }
  for (int j = hi; j < je; ++j) out[j - jb] = at(j);
  return out;
}

inline double term(float v, bool square) {
  const double d = v;
  return square ? d * d : d;  // a float's square is exact in double
}

// Output x's window is terms x … x + k − 1. OpenCV's row sum adds the first window's terms one by
// one from 0, then gets each next window as the last plus (entering − leaving), the difference
// taken first. A tile [c0, c1) of outputs continues the chain from `s`, output c0 − 1's sum, and
// reads terms from jb = (c0 > 0 ? c0 − 1 : 0), p[j − jb].
double chain_one(const float* p, bool square, int c0, int c1, int k, double s, double* out) {
  const int jb = c0 > 0 ? c0 - 1 : 0;
  int x = c0;
  if (c0 == 0) {
    s = 0.0;
    for (int t = 0; t < k; ++t) s += term(p[t], square);
    out[0] = s;
    x = 1;
  }
  for (; x < c1; ++x) {
    s += term(p[x - 1 + k - jb], square) - term(p[x - 1 - jb], square);
    out[x - c0] = s;
  }
  return s;
}

#if CV_SIMD128_64F
// Two rows' n terms interleaved as doubles: element j is (row a's term j, row b's term j).
void interleave(const float* pa, const float* pb, bool square, int n, double* out) {
  int j = 0;
  for (; j + 4 <= n; j += 4) {
    cv::v_float32x4 lo, hi;
    cv::v_zip(cv::v_load(pa + j), cv::v_load(pb + j), lo, hi);
    cv::v_float64x2 t0 = cv::v_cvt_f64(lo), t1 = cv::v_cvt_f64_high(lo);
    cv::v_float64x2 t2 = cv::v_cvt_f64(hi), t3 = cv::v_cvt_f64_high(hi);
    if (square) {
      t0 = t0 * t0;
      t1 = t1 * t1;
      t2 = t2 * t2;
      t3 = t3 * t3;
    }
    double* o = out + 2 * j;
    cv::v_store(o, t0);
    cv::v_store(o + 2, t1);
    cv::v_store(o + 4, t2);
    cv::v_store(o + 6, t3);
  }
  for (; j < n; ++j) {
    out[2 * j] = term(pa[j], square);
    out[2 * j + 1] = term(pb[j], square);
  }
}

// chain_one for four rows at once: two pairs of rows, one row per lane, from their interleaved
// terms (ta: rows 0 and 1, tb: rows 2 and 3); the two pairs' chains of additions overlap.
void chain_four(const double* ta, const double* tb, int c0, int c1, int k, cv::v_float64x2* s,
                double* const* out) {
  const int jb = c0 > 0 ? c0 - 1 : 0;
  const auto at = [&](const double* t, int j) { return cv::v_load(t + 2 * (j - jb)); };
  cv::v_float64x2 sa = s[0], sb = s[1];
  int x = c0;
  if (c0 == 0) {
    sa = cv::v_setzero_f64();
    sb = cv::v_setzero_f64();
    for (int i = 0; i < k; ++i) {
      sa = sa + at(ta, i);
      sb = sb + at(tb, i);
    }
    cv::v_store_low(out[0], sa);
    cv::v_store_high(out[1], sa);
    cv::v_store_low(out[2], sb);
    cv::v_store_high(out[3], sb);
    x = 1;
  }
  for (; x + 2 <= c1; x += 2) {
    const cv::v_float64x2 sa1 = sa + (at(ta, x - 1 + k) - at(ta, x - 1));
    const cv::v_float64x2 sb1 = sb + (at(tb, x - 1 + k) - at(tb, x - 1));
    sa = sa1 + (at(ta, x + k) - at(ta, x));
    sb = sb1 + (at(tb, x + k) - at(tb, x));
    cv::v_store(out[0] + x - c0, cv::v_combine_low(sa1, sa));
    cv::v_store(out[1] + x - c0, cv::v_combine_high(sa1, sa));
    cv::v_store(out[2] + x - c0, cv::v_combine_low(sb1, sb));
    cv::v_store(out[3] + x - c0, cv::v_combine_high(sb1, sb));
  }
  for (; x < c1; ++x) {
    sa = sa + (at(ta, x - 1 + k) - at(ta, x - 1));
    sb = sb + (at(tb, x - 1 + k) - at(tb, x - 1));
    cv::v_store_low(out[0] + x - c0, sa);
    cv::v_store_high(out[1] + x - c0, sa);
    cv::v_store_low(out[2] + x - c0, sb);
    cv::v_store_high(out[3] + x - c0, sb);
  }
  s[0] = sa;
  s[1] = sb;
}
#endif

// OpenCV's column sum over `count` consecutive output rows: for each, the running sum plus the
// entering row, scaled and rounded to float, then the leaving row taken off. The running sum stays
// in registers across the rows.
void column_steps(double* sum, const double* const* leaving, const double* const* entering, float* const* out,
                  int count, int width, double scale) {
  int x = 0;
#if CV_SIMD128_64F
  const cv::v_float64x2 sc = cv::v_setall_f64(scale);
  for (; x + 4 <= width; x += 4) {
    cv::v_float64x2 a = cv::v_load(sum + x), b = cv::v_load(sum + x + 2);
    for (int i = 0; i < count; ++i) {
      a = a + cv::v_load(entering[i] + x);
      b = b + cv::v_load(entering[i] + x + 2);
      cv::v_store(out[i] + x, cv::v_cvt_f32(a * sc, b * sc));
      a = a - cv::v_load(leaving[i] + x);
      b = b - cv::v_load(leaving[i] + x + 2);
    }
    cv::v_store(sum + x, a);
    cv::v_store(sum + x + 2, b);
  }
#endif
  for (; x < width; ++x) {
    double s = sum[x];
    for (int i = 0; i < count; ++i) {
      s = s + entering[i][x];
      out[i][x] = static_cast<float>(s * scale);
      s = s - leaving[i][x];
    }
    sum[x] = s;
  }
}

// A thread's buffers, grown and never shrunk, so its calls reuse them (no faults, no zeroing).
struct Scratch {
  std::vector<float> padded, means;
  std::vector<double> interleaved, sums, column, state;
  bool busy = false;  // a box_means() call on this thread is using them
};

template <typename T>
T* grown(std::vector<T>& v, std::size_t n) {
  if (v.size() < n) v.resize(n);
  return v.data();
}

// The tiled running sums of up to kMaxTerms terms, in OpenCV's order of additions.
class BoxRunner {
 public:
  BoxRunner(std::initializer_list<BoxTerm> terms, int k) : k_(k), half_(k / 2), ring_(k + kRowsAtOnce - 1) {
    for (const BoxTerm& t : terms) sources_[static_cast<std::size_t>(terms_++)] = source_of(t);
    const BoxTerm& first = *terms.begin();
    rows_ = first.a->rows;
    width_ = first.a->cols;
    // A call made from inside another's emit gets buffers of its own.
    thread_local Scratch shared;
    Scratch& scratch = shared.busy ? own_ : shared;
    scratch.busy = true;
    busy_ = &scratch.busy;
    const auto n = static_cast<std::size_t>(terms_);
    const auto span = static_cast<std::size_t>(kTile + k);
    padded_ = grown(scratch.padded, kRowsAtOnce * span);
    interleaved_ = grown(scratch.interleaved, 2 * kRowsAtOnce * span);
    sums_ = grown(scratch.sums, n * static_cast<std::size_t>(ring_) * kTile);
    column_ = grown(scratch.column, n * kTile);
    state_ = grown(scratch.state, n * static_cast<std::size_t>(rows_ + k));
    means_ = grown(scratch.means, n * kRowsAtOnce * kTile);
  }

  ~BoxRunner() { *busy_ = false; }
  BoxRunner(const BoxRunner&) = delete;
  BoxRunner& operator=(const BoxRunner&) = delete;

  void run(const BoxEmit& emit) {
    const double scale = 1.0 / (static_cast<double>(k_) * static_cast<double>(k_));
    for (int c0 = 0; c0 < width_; c0 += kTile) {
      const int c1 = std::min(width_, c0 + kTile), tw = c1 - c0;
      for (int t = 0; t < terms_; ++t) start_tile(t, c0, c1);
      for (int m = 0; m < rows_; m += kRowsAtOnce) {
        const int count = std::min(kRowsAtOnce, rows_ - m);
        std::array<const float*, kMaxTerms> means{};
        for (int t = 0; t < terms_; ++t) {
          make_sums(t, m + k_ - 1, count, c0, c1);
          const double* leaving[kRowsAtOnce];
          const double* entering[kRowsAtOnce];
          float* out[kRowsAtOnce];
          for (int i = 0; i < count; ++i) {
            leaving[i] = ring_row(t, m + i);
            entering[i] = ring_row(t, m + i + k_ - 1);
            out[i] = mean_row(t, i);
          }
          column_steps(column(t), leaving, entering, out, count, tw, scale);
        }
        for (int i = 0; i < count; ++i) {
          for (int t = 0; t < terms_; ++t) means[static_cast<std::size_t>(t)] = mean_row(t, i);
          emit(m + i, c0, c1, means.data());
        }
      }
    }
  }

 private:
  double* ring_row(int t, int window_row) {
    return sums_ + (static_cast<std::size_t>(t) * static_cast<std::size_t>(ring_) +
                    static_cast<std::size_t>(window_row % ring_)) *
                       kTile;
  }
  double* column(int t) { return column_ + static_cast<std::size_t>(t) * kTile; }
  float* mean_row(int t, int i) {
    return means_ + (static_cast<std::size_t>(t) * kRowsAtOnce + static_cast<std::size_t>(i)) * kTile;
  }

  // The tile's first k − 1 window rows, summed down each column from 0.
  void start_tile(int t, int c0, int c1) {
    for (int r = 0; r < k_ - 1; r += kRowsAtOnce) make_sums(t, r, std::min(kRowsAtOnce, k_ - 1 - r), c0, c1);
    double* col = column(t);
    std::fill_n(col, c1 - c0, 0.0);
    for (int r = 0; r < k_ - 1; ++r) {
      const double* s = ring_row(t, r);
      for (int x = 0; x < c1 - c0; ++x) col[x] += s[x];
    }
  }

  // Term t's row sums over the tile [c0, c1) of window rows first … first + count − 1 into their
  // ring slots; each row's running sum continues from its state after the last tile.
  void make_sums(int t, int first, int count, int c0, int c1) {
    const Source& src = sources_[static_cast<std::size_t>(t)];
    const bool square = src.kind == Kind::square;
    const int jb = c0 > 0 ? c0 - 1 : 0, je = c1 - 1 + k_, span = kTile + k_;
    double* state = state_ + static_cast<std::size_t>(t) * static_cast<std::size_t>(rows_ + k_) + first;
    const float* p[kRowsAtOnce];
    for (int i = 0; i < count; ++i) p[i] = terms_of(src, half_, first + i, jb, je, padded_ + i * span);
#if CV_SIMD128_64F
    if (count == kRowsAtOnce) {
      double* ta = interleaved_;
      double* tb = interleaved_ + 2 * span;
      interleave(p[0], p[1], square, je - jb, ta);
      interleave(p[2], p[3], square, je - jb, tb);
      cv::v_float64x2 s[2] = {cv::v_load(state), cv::v_load(state + 2)};
      double* out[kRowsAtOnce] = {ring_row(t, first), ring_row(t, first + 1), ring_row(t, first + 2),
                                  ring_row(t, first + 3)};
      chain_four(ta, tb, c0, c1, k_, s, out);
      cv::v_store(state, s[0]);
      cv::v_store(state + 2, s[1]);
      return;
    }
#endif
    for (int i = 0; i < count; ++i)
      state[i] = chain_one(p[i], square, c0, c1, k_, state[i], ring_row(t, first + i));
  }

  Scratch own_;
  bool* busy_ = nullptr;
  std::array<Source, kMaxTerms> sources_{};
  int terms_ = 0, k_, half_, ring_, rows_ = 0, width_ = 0;
  float* padded_ = nullptr;
  double* interleaved_ = nullptr;
  double* sums_ = nullptr;
  double* column_ = nullptr;
  double* state_ = nullptr;
  float* means_ = nullptr;
};

// OpenCV's own normalised box filter of `image` (of its squares with `square`), BORDER_REFLECT.
void opencv_box(const cv::Mat& image, cv::Mat& mean, int k, bool square) {
  if (square)
    cv::sqrBoxFilter(image, mean, CV_32F, cv::Size(k, k), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  else
    cv::boxFilter(image, mean, CV_32F, cv::Size(k, k), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
}

// Where the tiled sums do not apply (k < 7, an image smaller than its window, one row or one
// column): each term's image and OpenCV's box filter of it, handed out row by row.
void box_means_by_opencv(std::initializer_list<BoxTerm> terms, int k, const BoxEmit& emit) {
  std::vector<cv::Mat> means;
  for (const BoxTerm& t : terms) {
    cv::Mat image, mean;
    if (t.kind == Kind::product)
      cv::multiply(*t.a, *t.b, image);
    else if (t.kind == Kind::abs_difference)
      cv::absdiff(*t.a, *t.b, image);
    else if (t.kind == Kind::abs_sum)
      cv::add(cv::Mat(cv::abs(*t.a)), cv::Mat(cv::abs(*t.b)), image);
    else
      image = *t.a;
    opencv_box(image, mean, k, t.kind == Kind::square);
    means.push_back(mean);
  }
  std::array<const float*, kMaxTerms> rows{};
  for (int y = 0; y < means.front().rows; ++y) {
    for (std::size_t t = 0; t < means.size(); ++t) rows[t] = means[t].ptr<float>(y);
    emit(y, 0, means.front().cols, rows.data());
  }
}

bool tiled_sums_apply(std::initializer_list<BoxTerm> terms, int k) {
  if (k < 7) return false;
  for (const BoxTerm& t : terms) {
    // OpenCV's sqrBoxFilter shrinks the window of a one-row or one-column image to that row or
    // column; OpenCV itself does those.
    if (t.a->rows == 1 || t.a->cols == 1) return false;
    cv::Size whole = t.a->size();
    cv::Point ofs;
    if (t.kind == Kind::value || t.kind == Kind::square) t.a->locateROI(whole, ofs);
    if (whole.width < k || whole.height < k) return false;
  }
  return true;
}

void check_terms(std::initializer_list<BoxTerm> terms, int k) {
  CV_Assert(terms.size() >= 1 && terms.size() <= static_cast<std::size_t>(kMaxTerms));
  CV_Assert(k >= 1 && k % 2 == 1);
  const cv::Size size = terms.begin()->a ? terms.begin()->a->size() : cv::Size();
  for (const BoxTerm& t : terms) {
    CV_Assert(t.a && t.a->type() == CV_32FC1 && t.a->size() == size && !t.a->empty());
    if (t.kind != Kind::value && t.kind != Kind::square)
      CV_Assert(t.b && t.b->type() == CV_32FC1 && t.b->size() == size);
  }
}

}  // namespace

void box_means(std::initializer_list<BoxTerm> terms, int k, const BoxEmit& emit) {
  check_terms(terms, k);
  if (!tiled_sums_apply(terms, k)) {
    box_means_by_opencv(terms, k, emit);
    return;
  }
  BoxRunner(terms, k).run(emit);
}

namespace {

void box_into(const cv::Mat& src, cv::Mat& dst, int k, Kind kind) {
  if (src.type() != CV_32FC1 || src.empty() || k < 1 || k % 2 == 0 || !tiled_sums_apply({{kind, &src}}, k)) {
    opencv_box(src, dst, k, kind == Kind::square);
    return;
  }
  // Written row by row while later rows are still read: an output sharing the input's buffer goes
  // to a fresh image first.
  const bool shared = !dst.empty() && dst.datastart == src.datastart;
  cv::Mat fresh;
  cv::Mat& out = shared ? fresh : dst;
  out.create(src.size(), CV_32F);
  box_means({{kind, &src, nullptr}}, k, [&](int y, int x0, int x1, const float* const* means) {
    std::memcpy(out.ptr<float>(y) + x0, means[0], static_cast<std::size_t>(x1 - x0) * sizeof(float));
  });
  if (shared) fresh.copyTo(dst);
}

}  // namespace

void box_mean(const cv::Mat& src, cv::Mat& dst, int k) { box_into(src, dst, k, Kind::value); }

void box_mean_of_squares(const cv::Mat& src, cv::Mat& dst, int k) { box_into(src, dst, k, Kind::square); }

}  // namespace psfcam::pipeline
