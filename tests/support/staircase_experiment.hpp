#pragma once
// The staircase comparison of thesis §4.4.1 (Table 1): the optimised coded pair against a circular
// pair and two focal planes, rendered by the simulator and processed by the coded_pair runner.
// Shared by tests/unit/coded/staircase_comparison_test.cpp and bench/coded_staircase.cpp.
// Header-only; include dir tests/support; needs PSFCAM_SOURCE_DIR (the shipped pair's files).
//
// Set-up (the thesis's where it gives it, our choice where it does not, said here once):
// - 50 mm lens, 10 µm pixels, staircase of 8 fronto-parallel steps 0.8–1.8 m (the simulator's
//   default), the sim-lcos rig with the sensor moving and the lens fixed (the thesis moves the
//   sensor for two focal planes; it also keeps every depth measured from one lens position) and
//   photomask apertures (no LCoS leak: the thesis's synthetic patterns are ideal).
// - One lens for all three: f/7.25 (A = 6.9 mm), which gives the coded pair, focused at 1.2 m, a
//   largest blur of 15.0 px at 0.8 m (thesis "about 15") and 10.0 px at 1.8 m; the circular pair,
//   focused at 0.8 m, then reaches 25.5 px at 1.8 m (thesis "about 30": it does not say whether
//   the lens was the same) and the two focal planes (0.8 m and 1.8 m) 25.5 and −24.6 px.
// - Coded pair: config/apertures/pair-A/B (optimised at d* = 15 px, σ = 0.005, shot model).
//   Circular pair: radius ratio 1.5 (circular, circular:0.6667). Two focal planes: the circular
//   aperture twice.
// - Noise, two protocols. `kThesis`: "identical Gaussian noise (σ = 0.005) is added to all the
//   synthesized images" — each noise-free frame is divided by its aperture's throughput (so every
//   image has the sharp image's brightness, unit-sum PSFs) and gets N(0, 0.005²); processed with
//   the same_sigma noise model. `kPhysical`: the simulator's Poisson–Gaussian noise at one
//   exposure for both frames (smaller openings give darker, noisier images; docs/methods.md §3, the light
//   each aperture passes), written as a session and run through run_session with the shot model.
// - Every method: the hypothesis range is image A's blur over 0.8–1.8 m widened by 1 px (not below
//   0 when A is focused at the nearest point), 1 px coarse and 0.5 px fine steps, up to 60
//   hypotheses (so every method gets its fine pass), 11 px window, no registration (the simulated pair is
//   aligned; ECC on two differently focused images moved them by about 1 px, which would only measure the
//   registration).
// - Prior: the runner's default unless Setup::prior_scale fixes the scale of the 1/f² prior (1e-3
//   is for images of std ≈ 0.2; matched_prior_scale: the weak wood texture has std 0.04) or
//   Setup::fit_prior has the runner fit it to the pair (prior_scale=auto).
// - Scores over the frame less a 16 px border (the reflect padding at the frame edge is wrong
//   within half the largest blur, 13 px): depth RMSE (mm, the runner's depth.tif against the
//   simulator's depth), blur RMSE (px of image A's blur against the simulator's blur of frame A),
//   all-in-focus RMSE (grey levels 0..1, against the sharp radiance after matching the means: the
//   runner returns it in image A's brightness).

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <limits>
#include <nlohmann/json.hpp>
#include <numbers>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/optics/aperture.hpp"
#include "psfcam/pipeline/coded/coded_runs.hpp"
#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::testing::staircase {

enum class Method { kCodedPair, kCircularPair, kTwoFocalPlanes };
enum class NoiseProtocol { kThesis, kPhysical };

inline const std::vector<Method>& methods() {
  static const std::vector<Method> m{Method::kCodedPair, Method::kCircularPair, Method::kTwoFocalPlanes};
  return m;
}

struct MethodNames {
  const char* id;
  const char* label;
};

// Indexed by Method.
inline const MethodNames& method_names(Method m) {
  static const MethodNames names[] = {{"coded_pair", "optimised coded pair (pair-A/B, focus 1.2 m)"},
                                      {"circular_pair", "circular pair, ratio 1.5 (focus 0.8 m)"},
                                      {"two_focal_planes", "two focal planes, circular (0.8 m, 1.8 m)"}};
  return names[static_cast<int>(m)];
}

inline std::string method_id(Method m) { return method_names(m).id; }
inline std::string method_label(Method m) { return method_names(m).label; }

struct Setup {
  int width = 256;
  int height = 192;
  std::string texture = "strong";  // strong | weak (wood)
  int seed = 3;
  double f_number = 7.25;
  double sigma = 0.005;
  NoiseProtocol noise = NoiseProtocol::kThesis;
  int border_px = 16;
  bool oracle_allfocus = false;  // also score the all-in-focus image at the true depths
  // The Wiener prior's scale (prior_scale of the runner); 0 = the runner's default. 1e-3 suits
  // images of std ≈ 0.2 (the strong texture); matched_prior_scale() gives the one for the
  // texture's contrast. fit_prior: prior_scale=auto, the scale fitted to the pair by the runner.
  double prior_scale = 0;
  bool fit_prior = false;
  // The runner's registration of B onto A (params.register): off in the thesis protocol, whose
  // frames are registered by construction; on, the default a user gets.
  bool register_pair = false;
};

// 1e-3·(std/0.2)²: the default prior scaled to the simulator's texture contrast (sim/src/texture.cpp:
// strong std 0.2, weak wood std 0.04) — the "average power spectrum of images like the scene"
// docs/methods.md §2 allows for A, known here from the scene rather than fitted.
inline double matched_prior_scale(const std::string& texture) {
  const double contrast = texture == "weak" ? 0.04 : 0.2;
  return 1e-3 * (contrast / 0.2) * (contrast / 0.2);
}

struct Score {
  Method method = Method::kCodedPair;
  double depth_rmse_mm = 0, blur_rmse_px = 0, allfocus_rmse = 0;
  double depth_median_abs_mm = 0;
  double blur_within_1px = 0;  // fraction of scored pixels whose blur of image A is within 1 px
  double input_rmse = 0;  // image A without noise against the sharp radiance (means matched): doing nothing
  // all-in-focus RMSE with every pixel deblurred at its true blur (eq 4.3 at the truth, no depth
  // search): the deblurring alone. Thesis protocol with Setup::oracle_allfocus only, else NaN.
  double oracle_allfocus_rmse = std::numeric_limits<double>::quiet_NaN();
  double time_s = 0;
  int pixels = 0, non_finite = 0;
  double blur_lo_px = 0, blur_hi_px = 0;  // hypothesis range (image A's blur)
  nlohmann::json report;                  // the runner's report.json
  cv::Mat depth_m, truth_depth_m;         // full frame, CV_32F
  cv::Mat allfocus, sharp;
};

inline nlohmann::json rig(const Setup& s) {
  nlohmann::json r = sim::load_rig("sim-lcos");
  r["optics"]["f_number"] = s.f_number;
  r["focus"]["mechanism"] = "sensor";
  r["devices"].erase("aperture");  // photomask: the patterns as given, no fill factor or leak
  r.erase("scene");
  return r;
}

inline std::string bank_file(const std::string& name) {
  return (std::filesystem::path(PSFCAM_SOURCE_DIR) / "config" / "apertures" / name).string();
}

inline nlohmann::json sim_params(Method m, const Setup& s) {
  nlohmann::json p = {{"width", s.width},
                      {"height", s.height},
                      {"seed", s.seed},
                      {"texture", s.texture},
                      {"noise", s.noise == NoiseProtocol::kThesis ? "none" : "physical"}};
  switch (m) {
    case Method::kCodedPair:
      p["aperture_a"] = bank_file("pair-A.json");
      p["aperture_b"] = bank_file("pair-B.json");
      p["focus_m"] = 1.2;
      break;
    case Method::kCircularPair:
      p["aperture_a"] = "circular";
      p["aperture_b"] = "circular:0.6667";
      p["focus_m"] = 0.8;
      break;
    case Method::kTwoFocalPlanes:
      p["baseline"] = "two_focal_planes";  // circular twice, focus 0.8 m then 1.8 m
      break;
  }
  return p;
}

// Signed blur (px) of a point at z_m with the lens focused at focus_m (thin lens, fixed lens).
inline double blur_px(const nlohmann::json& rig, double focus_m, double z_m) {
  const double f = rig["optics"]["focal_length_mm"], n = rig["optics"]["f_number"],
               p = rig["optics"]["pixel_pitch_um"];
  const double s = 1.0 / (1.0 / f - 1.0 / (focus_m * 1e3));
  const double v = 1.0 / (1.0 / f - 1.0 / (z_m * 1e3));
  return f / n * (s - v) / v / (p * 1e-3);
}

inline cv::Mat aperture_transmittance(const nlohmann::json& spec) {
  return optics::named_aperture(spec.get<std::string>()).transmittance;
}

inline double rms(const cv::Mat& a, const cv::Mat& b, int border, int* pixels = nullptr,
                  int* non_finite = nullptr) {
  double sum2 = 0;
  int n = 0, bad = 0;
  for (int y = border; y < a.rows - border; ++y)
    for (int x = border; x < a.cols - border; ++x) {
      const double e = double(a.at<float>(y, x)) - double(b.at<float>(y, x));
      if (!std::isfinite(e)) {
        ++bad;
        continue;
      }
      sum2 += e * e;
      ++n;
    }
  if (pixels) *pixels = n;
  if (non_finite) *non_finite = bad;
  return n > 0 ? std::sqrt(sum2 / n) : std::numeric_limits<double>::quiet_NaN();
}

// Fraction of the finite pixels (leaving out `border`) where |a − b| ≤ tol.
inline double within(const cv::Mat& a, const cv::Mat& b, double tol, int border) {
  long n = 0, ok = 0;
  for (int y = border; y < a.rows - border; ++y)
    for (int x = border; x < a.cols - border; ++x) {
      const double d = std::abs(double(a.at<float>(y, x)) - double(b.at<float>(y, x)));
      if (!std::isfinite(d)) continue;
      ++n;
      ok += d <= tol;
    }
  return n > 0 ? static_cast<double>(ok) / n : std::numeric_limits<double>::quiet_NaN();
}

inline double median_abs(const cv::Mat& a, const cv::Mat& b, int border) {
  std::vector<double> e;
  for (int y = border; y < a.rows - border; ++y)
    for (int x = border; x < a.cols - border; ++x) {
      const double d = std::abs(double(a.at<float>(y, x)) - double(b.at<float>(y, x)));
      if (std::isfinite(d)) e.push_back(d);
    }
  if (e.empty()) return std::numeric_limits<double>::quiet_NaN();
  std::nth_element(e.begin(), e.begin() + e.size() / 2, e.end());
  return e[e.size() / 2];
}

// The two-image Wiener estimate (eq 4.3) at each step's true blur, composed by the true blur map,
// with the prior's scale fixed at prior_scale.
inline double oracle_allfocus_rmse(const pipeline::coded::CodedInput& a, const pipeline::coded::CodedInput& b,
                                   const sim::SimulatedSession& session, const nlohmann::json& rig,
                                   const Setup& s, double prior_scale) {
  const auto& frames = session.meta["frames"];
  const double fa = frames[0]["focus_distance_m"].get<double>(),
               fb = frames[1]["focus_distance_m"].get<double>();
  const pipeline::coded::BlurMap map =
      std::abs(fa - fb) > 1e-6
          ? pipeline::coded::two_focus_blur_map(rig["optics"]["focal_length_mm"], s.f_number,
                                                rig["optics"]["pixel_pitch_um"], fa, fb)
          : pipeline::coded::same_focus_blur_map();
  const cv::Mat& truth = session.blur_px.at(0);
  std::vector<float> values;  // one blur per step (a pixel's visible surface)
  for (int y = 0; y < truth.rows; ++y)
    for (int x = 0; x < truth.cols; ++x) {
      const float v = truth.at<float>(y, x);
      if (std::none_of(values.begin(), values.end(), [&](float u) { return std::abs(u - v) < 1e-4f; }))
        values.push_back(v);
    }
  cv::Mat composed(truth.size(), CV_32F, cv::Scalar(0));
  for (const float v : values) {
    pipeline::coded::PairDfdSettings ps;
    ps.sigma1 = ps.sigma2 = s.sigma;
    ps.prior.scale = prior_scale;
    ps.value_min = ps.value_max = v;
    ps.register_pair = false;
    const pipeline::coded::PairDfdResult r =
        pipeline::coded::pair_dfd(a.image, b.image, a.transmittance, b.transmittance, map, ps);
    r.allfocus.copyTo(composed, cv::abs(truth - v) < 1e-4f);
  }
  const cv::Mat& sharp = session.sharp.at(0);
  const cv::Rect inner(s.border_px, s.border_px, sharp.cols - 2 * s.border_px, sharp.rows - 2 * s.border_px);
  composed.convertTo(composed, CV_32F, cv::mean(sharp(inner))[0] / cv::mean(composed(inner))[0]);
  return rms(composed, sharp, s.border_px);
}

// Renders the staircase for one method, runs the coded_pair runner into work_dir (created; the
// caller removes it) and scores it against the simulator's ground truth.
inline Score run(Method m, const Setup& s, const std::filesystem::path& work_dir) {
  const nlohmann::json r = rig(s);
  const nlohmann::json sp = sim_params(m, s);
  const sim::SimulatedSession session = sim::simulate("staircase", "coded_pair", r, sp);
  const auto& frames = session.meta["frames"];
  const double focus_a = frames[0]["focus_distance_m"].get<double>();
  const double focus_b = frames[1]["focus_distance_m"].get<double>();
  Score out;
  out.method = m;
  const double near_m = 0.8, far_m = 1.8;
  const double b_near = blur_px(r, focus_a, near_m), b_far = blur_px(r, focus_a, far_m);
  // widened by 1 px, but not across the focal plane when the whole scene lies on one side of it
  // (focus at the nearest point): a point-symmetric aperture's W(−b) equals W(b), and the argmin
  // takes the first of equal minima, which put the circular pair's nearest step 17 mm in front
  out.blur_lo_px = std::min(b_near, b_far) - 1.0;
  out.blur_hi_px = std::max(b_near, b_far) + 1.0;
  if (std::min(b_near, b_far) >= -1e-6) out.blur_lo_px = 0.0;
  nlohmann::json params = {{"blur_range", {out.blur_lo_px, out.blur_hi_px}},
                           {"coarse_step_px", 1.0},
                           {"fine_step_px", 0.5},
                           {"max_hypotheses", 60},
                           {"window_px", 11},
                           {"register", s.register_pair}};
  if (s.prior_scale > 0) params["prior_scale"] = s.prior_scale;
  if (s.fit_prior) params["prior_scale"] = "auto";
  std::filesystem::remove_all(work_dir);
  std::filesystem::create_directories(work_dir);
  const std::filesystem::path out_dir = work_dir / "out";
  if (s.noise == NoiseProtocol::kThesis) {
    params["noise_model"] = "same_sigma";
    pipeline::coded::CodedRunContext ctx;
    ctx.params = params;
    ctx.rig = r;
    ctx.focus_distance_m = focus_a;
    ctx.focus_distance_b_m = focus_b;
    ctx.sigma = s.sigma;
    ctx.sigma_source = "thesis protocol: identical Gaussian noise on normalised images";
    ctx.light_model = {{"device", "photomask"}};
    cv::RNG rng(static_cast<std::uint64_t>(s.seed) * 7919u + 17u);
    std::vector<pipeline::coded::CodedInput> in;
    for (int i = 0; i < 2; ++i) {
      const cv::Mat t = aperture_transmittance(sp.contains(i == 0 ? "aperture_a" : "aperture_b")
                                                   ? sp[i == 0 ? "aperture_a" : "aperture_b"]
                                                   : nlohmann::json("circular"));
      // the simulator's signal is 1 for a white surface through the open circle; an aperture
      // passes mean(t)·4/π of that (sim/src/psf.cpp aperture_throughput)
      const double throughput = cv::mean(t)[0] * 4.0 / std::numbers::pi;
      cv::Mat img, noise(session.signal[i].size(), CV_32F);
      session.signal[i].convertTo(img, CV_32F, 1.0 / throughput);
      rng.fill(noise, cv::RNG::NORMAL, 0.0, s.sigma);
      img += noise;
      in.push_back({img, t, i == 0 ? "A" : "B"});
    }
    out.report = pipeline::coded::run_coded_pair(in[0], in[1], ctx, out_dir);
    // at the prior the run used (fitted or fixed)
    if (s.oracle_allfocus)
      out.oracle_allfocus_rmse =
          oracle_allfocus_rmse(in[0], in[1], session, r, s, out.report["prior"]["scale"].get<double>());
  } else {
    params["noise_model"] = "shot";
    const std::filesystem::path sdir = work_dir / "session";
    sim::write_session(session, sdir);
    pipeline::RunContext ctx;
    ctx.session_dir = sdir;
    ctx.out_dir = out_dir;
    ctx.params = params;
    out.report = pipeline::run_session("coded_pair", ctx);
  }
  out.time_s = out.report.value("total_ms", 0.0) / 1e3;
  out.depth_m = imageio::read_tiff(out_dir / "depth.tif").at(0);
  const cv::Mat blur = imageio::read_tiff(out_dir / "blur.tif").at(0);
  out.allfocus = imageio::read_tiff(out_dir / "allfocus.tif").at(0);
  out.truth_depth_m = session.depth.at(0);
  out.sharp = session.sharp.at(0);
  cv::Mat depth_mm, truth_mm;
  out.depth_m.convertTo(depth_mm, CV_32F, 1e3);
  out.truth_depth_m.convertTo(truth_mm, CV_32F, 1e3);
  out.depth_rmse_mm = rms(depth_mm, truth_mm, s.border_px, &out.pixels, &out.non_finite);
  out.depth_median_abs_mm = median_abs(depth_mm, truth_mm, s.border_px);
  out.blur_rmse_px = rms(blur, session.blur_px.at(0), s.border_px);
  out.blur_within_1px = within(blur, session.blur_px.at(0), 1.0, s.border_px);
  const cv::Rect inner(s.border_px, s.border_px, out.sharp.cols - 2 * s.border_px,
                       out.sharp.rows - 2 * s.border_px);
  cv::Mat scaled;
  out.allfocus.convertTo(scaled, CV_32F, cv::mean(out.sharp(inner))[0] / cv::mean(out.allfocus(inner))[0]);
  out.allfocus_rmse = rms(scaled, out.sharp, s.border_px);
  session.signal[0].convertTo(scaled, CV_32F,
                              cv::mean(out.sharp(inner))[0] / cv::mean(session.signal[0](inner))[0]);
  out.input_rmse = rms(scaled, out.sharp, s.border_px);
  return out;
}

}  // namespace psfcam::testing::staircase
