#include "psfcam/sim/simulate.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <ctime>
#include <fstream>
#include <limits>
#include <opencv2/imgproc.hpp>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/optics/aperture.hpp"
#include "psfcam/optics/sweep_plan.hpp"
#include "psfcam/sim/renderer.hpp"
#include "psfcam/sim/rig_model.hpp"
#include "psfcam/sim/rig_renderer.hpp"
#include "psfcam/sim/scene.hpp"
#include "psfcam/sim/sensor.hpp"

namespace psfcam::sim {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

double num(const nlohmann::json& p, const char* key, double fallback) {
  if (!p.contains(key) || p[key].is_null()) return fallback;
  if (!p[key].is_number()) throw SimError(key, "expected a number");
  return p[key].get<double>();
}

// An aperture given as a name / file (optics::named_aperture) or as an inline 2-D array.
optics::AperturePattern aperture_param(const nlohmann::json& p, const char* key,
                                       const std::string& fallback) {
  if (!p.contains(key)) return optics::named_aperture(fallback);
  const auto& v = p[key];
  try {
    if (v.is_string()) return optics::named_aperture(v.get<std::string>());
    if (v.is_array() && !v.empty() && v[0].is_array()) {
      const int n = static_cast<int>(v.size());
      cv::Mat m(n, n, CV_32F);
      for (int r = 0; r < n; ++r) {
        if (!v[static_cast<std::size_t>(r)].is_array() ||
            static_cast<int>(v[static_cast<std::size_t>(r)].size()) != n)
          throw SimError(key, "expected a square array of rows");
        for (int c = 0; c < n; ++c)
          m.at<float>(r, c) = v[static_cast<std::size_t>(r)][static_cast<std::size_t>(c)].get<float>();
      }
      optics::validate_transmittance(m, key);
      return {std::string(key), m, "given inline"};
    }
  } catch (const optics::ApertureError& e) {
    throw SimError(key, e.what());
  }
  throw SimError(key, "expected an aperture name, a pattern file or a square array");
}

nlohmann::json pattern_json(const cv::Mat& t) {
  nlohmann::json rows = nlohmann::json::array();
  for (int r = 0; r < t.rows; ++r) {
    nlohmann::json row = nlohmann::json::array();
    for (int c = 0; c < t.cols; ++c) row.push_back(std::round(t.at<float>(r, c) * 1e4) / 1e4);
    rows.push_back(row);
  }
  return rows;
}

nlohmann::json focus_json(double depth_mm) {
  if (!std::isfinite(depth_mm)) return nullptr;
  return depth_mm / 1000.0;
}

std::string utc_now() {
  const auto now = std::chrono::system_clock::now();
  const std::time_t t = std::chrono::system_clock::to_time_t(now);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

struct PlannedFrame {
  OpticalState state;
  std::string pattern_id;  // "" = open aperture
};

// In-focus frame index per pixel: where the signed blur crosses zero between consecutive frames
// (linear interpolation; blur is linear in the lens–sensor distance), else the frame with the
// smallest |blur| if that is within the circle of confusion, else NaN. A sign change counts only
// between frames that show one surface: a moving object passing over a pixel swaps the surface
// there, and the blur then jumps between two unrelated values (from +130 px of the wall to −4 px
// of a ball on the balls scene), which interpolated to an index where nothing was in focus. One
// surface's blur changes by about the sweep's step per frame, so a pair whose change exceeds 3×
// the pixel's median step is a change of surface.
cv::Mat in_focus_index(const std::vector<cv::Mat>& blur, double coc_px) {
  cv::Mat out(blur[0].size(), CV_32F, cv::Scalar(kNaN));
  std::vector<double> steps;
  steps.reserve(blur.size());
  for (int y = 0; y < out.rows; ++y)
    for (int x = 0; x < out.cols; ++x) {
      steps.clear();
      for (std::size_t i = 0; i + 1 < blur.size(); ++i) {
        const double b = blur[i].at<float>(y, x), b1 = blur[i + 1].at<float>(y, x);
        if (std::isfinite(b) && std::isfinite(b1)) steps.push_back(std::abs(b1 - b));
      }
      double max_step = std::numeric_limits<double>::infinity();
      if (!steps.empty()) {
        const auto mid = steps.begin() + static_cast<std::ptrdiff_t>(steps.size() / 2);
        std::nth_element(steps.begin(), mid, steps.end());
        max_step = 3.0 * *mid;
      }
      double best = kNaN, best_abs = std::numeric_limits<double>::infinity();
      for (std::size_t i = 0; i < blur.size(); ++i) {
        const double b = blur[i].at<float>(y, x);
        if (!std::isfinite(b)) continue;
        if (std::abs(b) < best_abs) {
          best_abs = std::abs(b);
          best = static_cast<double>(i);
        }
        if (i + 1 < blur.size()) {
          const double b1 = blur[i + 1].at<float>(y, x);
          if (std::isfinite(b1) && b != b1 && ((b <= 0 && b1 >= 0) || (b >= 0 && b1 <= 0)) &&
              std::abs(b1 - b) <= max_step) {
            out.at<float>(y, x) = static_cast<float>(i + b / (b - b1));
            best_abs = -1;
            break;
          }
        }
      }
      if (best_abs >= 0 && best_abs <= coc_px) out.at<float>(y, x) = static_cast<float>(best);
    }
  return out;
}

std::vector<std::filesystem::path> rig_search_dirs() {
  std::vector<std::filesystem::path> dirs;
  if (const char* env = std::getenv("PSFCAM_RIG_DIR")) dirs.emplace_back(env);
#ifdef PSFCAM_SIM_SOURCE_DIR
  dirs.emplace_back(std::filesystem::path(PSFCAM_SIM_SOURCE_DIR) / "config" / "rigs");
  dirs.emplace_back(std::filesystem::path(PSFCAM_SIM_SOURCE_DIR) / "sim" / "rigs");
#endif
  dirs.emplace_back("/etc/psfcam/rigs");
  dirs.emplace_back("/usr/share/psfcam/rigs");  // the Debian package's rig profiles
  return dirs;
}

// What the mode planners share: the request, the rig and the scene's depth range.
struct PlanContext {
  const nlohmann::json& params;
  const RigOptics& optics;
  ExposureSettings& exposure;
  double near_mm, far_mm, period_us, full_well_exposure_us, frame_rate_hz;

  OpticalState state_at(double position_mm) const {
    OpticalState s;
    s.focus_start_mm = s.focus_end_mm = position_mm;
    s.width = optics.width;
    s.height = optics.height;
    s.bit_depth = optics.bit_depth;
    s.gain_db = exposure.gain_db;
    return s;
  }
  double focus_position(double focus_mm) const {
    return optics.position_for_lens_sensor_mm(image_distance_mm(optics.focal_length_mm, focus_mm));
  }
};

// The frames a mode captures, the plan that meta.json records and the aperture patterns shown.
struct Planned {
  std::vector<PlannedFrame> frames;
  nlohmann::json plan;
  nlohmann::json apertures = nlohmann::json::object();
};

// A sweep: the lens–sensor distance falls at the plan's constant speed; each exposure integrates it.
void plan_sweep_frames(const PlanContext& c, Planned& out) {
  const nlohmann::json& params = c.params;
  const RigOptics& optics = c.optics;
  ExposureSettings& exposure = c.exposure;
  const double period_us = c.period_us, near_mm = c.near_mm, far_mm = c.far_mm,
               frame_rate_hz = c.frame_rate_hz;
  const double full_well_exposure_us = c.full_well_exposure_us;
  std::vector<PlannedFrame>& planned = out.frames;
  nlohmann::json& plan = out.plan;
  exposure.exposure_us = num(params, "exposure_us", std::min(period_us, 0.8 * full_well_exposure_us));
  if (exposure.exposure_us > period_us) throw SimError("exposure_us", "longer than the frame period");
  optics::SweepRequest req;
  req.focal_length_mm = optics.focal_length_mm;
  req.f_number = optics.f_number;
  req.pixel_pitch_um = optics.pixel_pitch_um;
  req.coc_px = optics.coc_px;
  req.frame_rate_hz = frame_rate_hz;
  // A single-depth scene gets a sweep from 0.8× to 1.25× its depth around it.
  const bool single_depth = far_mm < near_mm * 1.001;
  req.z_min_m = num(params, "sweep_near_m", (single_depth ? 0.8 : 1.0) * near_mm / 1000.0);
  req.z_max_m = num(params, "sweep_far_m", (single_depth ? 1.25 : 1.0) * far_mm / 1000.0);
  req.mechanism = optics.mechanism == FocusMechanism::lens ? optics::FocusMechanism::lens
                                                           : optics::FocusMechanism::sensor;
  req.exposure_s = exposure.exposure_us * 1e-6;
  optics::SweepPlan sp;
  try {
    sp = optics::plan_sweep(req);
  } catch (const std::invalid_argument& e) {
    throw SimError("sweep", e.what());
  }
  // The lens–sensor distance falls at the plan's constant speed; each exposure integrates it.
  const double du = sp.speed_mm_s * exposure.exposure_us * 1e-6;
  for (const auto& f : sp.frames) {
    PlannedFrame pf;
    pf.state = c.state_at(0);
    pf.state.focus_start_mm = optics.position_for_lens_sensor_mm(f.lens_sensor_mm + du / 2);
    pf.state.focus_end_mm = optics.position_for_lens_sensor_mm(f.lens_sensor_mm - du / 2);
    planned.push_back(pf);
  }
  plan["sweep"] = {
      {"step_mm", sp.step_mm},          {"speed_mm_s", sp.speed_mm_s}, {"frame_count", sp.frame_count},
      {"frame_rate_hz", frame_rate_hz}, {"z_min_m", req.z_min_m},      {"z_max_m", req.z_max_m},
      {"u_start_mm", sp.u_start_mm},    {"u_end_mm", sp.u_end_mm},     {"coc_mm", sp.coc_mm}};
}

// coded_pair: A and B, through two apertures (or one aperture at two focus settings).
void plan_coded_pair_frames(const PlanContext& c, Planned& out) {
  const nlohmann::json& params = c.params;
  const double near_mm = c.near_mm, far_mm = c.far_mm;
  std::vector<PlannedFrame>& planned = out.frames;
  nlohmann::json& plan = out.plan;
  nlohmann::json& apertures = out.apertures;
  // baseline=two_focal_planes (thesis §4.4.1): one circular aperture, A focused at the nearest
  // and B at the farthest depth, unless apertures or focus distances are given.
  const std::string baseline = params.contains("baseline") && params["baseline"].is_string()
                                   ? params["baseline"].get<std::string>()
                               : params.contains("baseline") ? std::string("?")
                                                             : std::string("circular_pair");
  if (baseline != "circular_pair" && baseline != "two_focal_planes")
    throw SimError("baseline", "expected circular_pair or two_focal_planes");
  const bool two_planes = baseline == "two_focal_planes";
  const bool defaults = !params.contains("aperture_a") && !params.contains("aperture_b");
  const auto a = aperture_param(params, "aperture_a", "circular");
  const auto b = aperture_param(params, "aperture_b", two_planes ? "circular" : "circular:0.6667");
  // Circular pairs cannot tell front from behind: focus at the nearest point (thesis §4.4.1);
  // other pairs focus in the middle of the range in inverse depth.
  const double focus_mm = num(params, "focus_m", -1) > 0 ? num(params, "focus_m", 1) * 1000.0
                          : defaults || two_planes       ? near_mm
                                                         : 2.0 / (1.0 / near_mm + 1.0 / far_mm);
  const double focus_b_mm = num(params, "focus_b_m", -1) > 0 ? num(params, "focus_b_m", 1) * 1000.0
                            : two_planes                     ? far_mm
                                                             : focus_mm;
  for (const auto* ap : {&a, &b}) {
    PlannedFrame pf;
    pf.state = c.state_at(c.focus_position(ap == &a ? focus_mm : focus_b_mm));
    pf.state.aperture = ap->transmittance;
    pf.state.aperture_slot = ap == &a ? 0 : 1;
    pf.pattern_id = ap == &a ? "A" : "B";
    planned.push_back(pf);
    apertures[pf.pattern_id] = {
        {"id", ap->id}, {"description", ap->description}, {"pattern", pattern_json(ap->transmittance)}};
  }
  plan["focus_m"] = focus_mm / 1000.0;
  if (focus_b_mm != focus_mm) plan["focus_b_m"] = focus_b_mm / 1000.0;
  if (params.contains("baseline")) plan["baseline"] = baseline;
}

// coded_single: one exposure through one coded aperture.
void plan_coded_single_frame(const PlanContext& c, Planned& out) {
  const nlohmann::json& params = c.params;
  const double near_mm = c.near_mm;
  const auto a = aperture_param(params, "aperture", "levin2007");
  const double focus_mm = num(params, "focus_m", -1) > 0 ? num(params, "focus_m", 1) * 1000.0 : near_mm;
  PlannedFrame pf;
  pf.state = c.state_at(c.focus_position(focus_mm));
  pf.state.aperture = a.transmittance;
  pf.state.aperture_slot = 0;
  pf.pattern_id = "A";
  out.frames.push_back(pf);
  out.apertures["A"] = {
      {"id", a.id}, {"description", a.description}, {"pattern", pattern_json(a.transmittance)}};
  out.plan["focus_m"] = focus_mm / 1000.0;
}

// diffusion_pair: the lens focuses on the scene behind the diffuser; frame 1 with the diffuser.
void plan_diffusion_frames(const PlanContext& c, Planned& out) {
  const nlohmann::json& params = c.params;
  const double near_mm = c.near_mm, far_mm = c.far_mm;
  const double focus_mm = num(params, "focus_m", -1) > 0 ? num(params, "focus_m", 1) * 1000.0
                                                         : 2.0 / (1.0 / near_mm + 1.0 / far_mm);
  for (int i = 0; i < 2; ++i) {
    PlannedFrame pf;
    pf.state = c.state_at(c.focus_position(focus_mm));
    pf.state.diffuser_in = i == 1;
    out.frames.push_back(pf);
  }
  out.plan["focus_m"] = focus_mm / 1000.0;
}

Planned plan_frames(const std::string& mode, const PlanContext& c) {
  Planned out;
  out.plan = {{"mode", mode}};
  if (mode == "sweep") {
    plan_sweep_frames(c, out);
    return out;
  }
  c.exposure.exposure_us = num(c.params, "exposure_us", 0.8 * c.full_well_exposure_us);
  if (mode == "coded_pair")
    plan_coded_pair_frames(c, out);
  else if (mode == "coded_single")
    plan_coded_single_frame(c, out);
  else
    plan_diffusion_frames(c, out);
  return out;
}

// Renders and exposes every planned frame: the frames, their truth and their meta.json records.
void render_frames(SceneRenderer& renderer, const SensorModel& sensor, const ExposureSettings& exposure,
                   const RigOptics& optics, const std::vector<PlannedFrame>& planned, double period_us,
                   const ProgressFn& progress, SimulatedSession& out, nlohmann::json& frames_meta,
                   nlohmann::json& frames_truth) {
  const Scene& sc = renderer.scene();
  const bool per_frame_truth = sc.dynamic() || optics.breathing_per_mm != 0.0;
  const double depth_scale = sc.relative_to_diffuser ? 1.0 : 1e-3;
  const double depth_offset = sc.relative_to_diffuser ? -sc.diffuser_distance_mm : 0.0;
  const std::int64_t realtime0_ns = 1'800'000'000'000'000'000LL;  // fixed, so sessions are reproducible
  for (std::size_t i = 0; i < planned.size(); ++i) {
    OpticalState st = planned[i].state;
    st.frame_index = i;
    st.exposure_us = exposure.exposure_us;
    st.exposure_start_ns = static_cast<std::int64_t>(std::llround(static_cast<double>(i) * period_us * 1e3));
    const cv::Mat signal = renderer.render_signal(st);
    ExposureSettings e = exposure;
    e.frame_index = i;
    out.frames.push_back(expose(signal, sensor, e));
    out.signal.push_back(signal);
    const FrameTruth t = renderer.truth(st);
    out.blur_px.push_back(t.blur_px);
    if (!t.diffusion_px.empty()) out.diffusion_px.push_back(t.diffusion_px);
    if (i == 0 || per_frame_truth) {
      out.sharp.push_back(t.sharp);
      cv::Mat d;
      t.depth_mm.convertTo(d, CV_32F, depth_scale, depth_offset * depth_scale);
      out.depth.push_back(d);
    }
    const double pos_mid = 0.5 * (st.focus_start_mm + st.focus_end_mm);
    const double focus_mm = in_focus_depth_mm(optics.focal_length_mm, optics.lens_sensor_mm(pos_mid));
    nlohmann::json fm = {
        {"index", i},
        {"sequence", i},
        {"sensor_timestamp_ns", st.exposure_start_ns},
        {"host_monotonic_ns",
         st.exposure_start_ns + static_cast<std::int64_t>(st.exposure_us * 1e3) + 1'000'000},
        {"host_realtime_ns",
         realtime0_ns + st.exposure_start_ns + static_cast<std::int64_t>(st.exposure_us * 1e3) + 1'000'000},
        {"commanded_position_mm", pos_mid},
        {"measured_position_mm", pos_mid},
        {"focus_start_mm", st.focus_start_mm},
        {"focus_end_mm", st.focus_end_mm},
        {"focus_distance_m", focus_json(focus_mm)},
        {"aperture_pattern",
         planned[i].pattern_id.empty() ? nlohmann::json(nullptr) : nlohmann::json(planned[i].pattern_id)},
        {"diffuser_in", st.diffuser_in},
        {"exposure_us", st.exposure_us},
        {"gain_db", st.gain_db}};
    if (!std::isfinite(focus_mm)) fm["focus_at_infinity"] = true;
    frames_meta.push_back(fm);
    double bmin, bmax;
    cv::minMaxLoc(t.blur_px, &bmin, &bmax, nullptr, nullptr, t.blur_px == t.blur_px);
    const cv::Matx23d shake = sc.shake_transform(i);
    nlohmann::json ft = {
        {"index", i},
        {"blur_min_px", bmin},
        {"blur_max_px", bmax},
        {"lens_sensor_mm", optics.lens_sensor_mm(pos_mid)},
        {"shake", {{shake(0, 0), shake(0, 1), shake(0, 2)}, {shake(1, 0), shake(1, 1), shake(1, 2)}}},
        {"expected_sigma_at_mean",
         expected_noise_sigma(
             sensor, e, cv::mean(signal)[0] * e.electrons_per_us * e.exposure_us / sensor.full_well_e)}};
    if (!t.diffusion_px.empty()) {
      double rmin, rmax;
      cv::minMaxLoc(t.diffusion_px, &rmin, &rmax, nullptr, nullptr, t.diffusion_px == t.diffusion_px);
      ft["diffusion_min_px"] = rmin;
      ft["diffusion_max_px"] = rmax;
    }
    frames_truth.push_back(ft);
    if (progress) progress(static_cast<int>(i + 1), static_cast<int>(planned.size()));
  }
}

nlohmann::json truth_json(const SceneRenderer& renderer, const SensorModel& sensor,
                          const ExposureSettings& exposure, const RigOptics& optics,
                          const std::string& scene_name, const std::string& mode, double near_mm,
                          double far_mm, bool per_frame_truth, bool has_diffusion,
                          nlohmann::json frames_truth) {
  const Scene& sc = renderer.scene();
  nlohmann::json layers = nlohmann::json::array();
  for (const auto& l : sc.layers)
    layers.push_back(
        {{"name", l.name},
         {"depth_mm", l.depth_mm.empty() ? nlohmann::json(l.constant_depth_mm) : nlohmann::json("per-pixel")},
         {"velocity_px_per_frame", {l.velocity_px_per_frame.x, l.velocity_px_per_frame.y}},
         {"depth_velocity_mm_per_frame", l.depth_velocity_mm_per_frame}});
  nlohmann::json files = {{"sharp", "sharp.tif"}, {"depth", "depth.tif"}, {"blur", "blur.tif"}};
  if (mode == "sweep") files["index"] = "index.tif";
  if (has_diffusion) files["diffusion"] = "diffusion.tif";
  const auto& rs = renderer.settings();
  return {{"format", "psfcam-sim-truth/1"},
          {"scene", scene_name},
          {"mode", mode},
          {"seed", sc.seed},
          {"scene_params", sc.params},
          {"frame_size", {optics.width, optics.height}},
          {"margin_px", sc.margin_px},
          {"depth_units", sc.relative_to_diffuser ? "mm from the diffuser" : "m from the lens"},
          {"diffuser_distance_mm",
           sc.relative_to_diffuser ? nlohmann::json(sc.diffuser_distance_mm) : nlohmann::json(nullptr)},
          {"depth_range_mm_from_lens", {near_mm, far_mm}},
          {"per_frame_pages", per_frame_truth},
          {"files", files},
          {"blur_convention",
           "signed diameter (px) of the aperture pattern's full frame at mid-exposure; > 0 behind the focal "
           "plane"},
          {"diffusion_convention", optics.diffuser_profile == DiffuserProfile::gaussian
                                       ? "Gaussian std r (px), eq 5.3"
                                       : "pillbox radius r (px), eq 5.3"},
          {"index_definition",
           "fractional frame index where the pixel's signed blur crosses zero (the visible surface at each "
           "frame's pixel); NaN outside the sweep"},
          {"noise",
           {{"model", to_string(exposure.model)},
            {"electrons_per_us_white", exposure.electrons_per_us},
            {"full_well_e", sensor.full_well_e},
            {"read_noise_e", sensor.read_noise_e},
            {"sigma_at_half_scale", expected_noise_sigma(sensor, exposure, 0.5)}}},
          {"renderer",
           {{"level_step_px", rs.level_step_px},
            {"diffusion_level_step_px", rs.diffusion_level_step_px},
            {"max_levels", rs.max_levels},
            {"diffuser_transmittance", rs.diffuser_transmittance},
            {"diffuser_veil", rs.diffuser_veil},
            {"lcos_fill_factor", optics.lcos_fill_factor},
            {"lcos_contrast", std::isfinite(optics.lcos_contrast) ? nlohmann::json(optics.lcos_contrast)
                                                                  : nlohmann::json(nullptr)}}},
          {"layers", layers},
          {"frames", frames_truth}};
}

}  // namespace

std::vector<std::string> mode_names() { return {"sweep", "coded_pair", "coded_single", "diffusion_pair"}; }

std::string default_rig_name(const std::string& mode) {
  return mode == "sweep" ? "sim-voicecoil" : "sim-lcos";
}

cv::Mat in_focus_index_in_frame(const SimulatedSession& session, int reference) {
  const int n = static_cast<int>(session.blur_px.size());
  if (session.mode != "sweep" || n == 0) throw SimError("mode", "an in-focus index needs a sweep session");
  if (reference < 0 || reference >= n)
    throw SimError("reference",
                   "frame " + std::to_string(reference) + " is outside the sweep of " + std::to_string(n));
  const auto& frames = session.truth.at("frames");
  const double margin = session.truth.at("margin_px").get<double>();
  auto transform = [&](int i) {  // canvas → canvas of frame i (the renderer's warp), as 3×3
    const auto& m = frames.at(static_cast<std::size_t>(i)).at("shake");
    return cv::Matx33d(m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], 0, 0, 1);
  };
  const cv::Matx33d to_canvas(1, 0, margin, 0, 1, margin, 0, 0, 1),
      from_canvas(1, 0, -margin, 0, 1, -margin, 0, 0, 1);
  const cv::Matx33d ref_inverse = transform(reference).inv();
  std::vector<cv::Mat> carried(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) {
    // A reference pixel q sees the scene point that frame i shows at M·q.
    const cv::Matx33d m = from_canvas * transform(i) * ref_inverse * to_canvas;
    const auto& blur = session.blur_px[static_cast<std::size_t>(i)];
    if (m == cv::Matx33d::eye()) {
      carried[static_cast<std::size_t>(i)] = blur;
      continue;
    }
    cv::warpAffine(blur, carried[static_cast<std::size_t>(i)],
                   cv::Matx23d(m(0, 0), m(0, 1), m(0, 2), m(1, 0), m(1, 1), m(1, 2)), blur.size(),
                   cv::INTER_NEAREST | cv::WARP_INVERSE_MAP, cv::BORDER_CONSTANT, cv::Scalar(kNaN));
  }
  return in_focus_index(carried, session.meta.at("rig").at("optics").value("coc_px", RigOptics{}.coc_px));
}

nlohmann::json load_rig(const std::string& name_or_path) {
  std::filesystem::path path(name_or_path);
  if (!std::filesystem::exists(path)) {
    path.clear();
    for (const auto& d : rig_search_dirs()) {
      const auto candidate = d / (name_or_path + ".json");
      if (std::filesystem::exists(candidate)) {
        path = candidate;
        break;
      }
    }
    if (path.empty()) throw SimError("rig", "no rig file or known rig named \"" + name_or_path + "\"");
  }
  std::ifstream in(path);
  if (!in) throw SimError("rig", "cannot open " + path.string());
  try {
    return nlohmann::json::parse(in);
  } catch (const nlohmann::json::exception& e) {
    throw SimError("rig", path.string() + " is not valid JSON: " + e.what());
  }
}

SimulatedSession simulate(const std::string& scene_name, const std::string& mode,
                          const nlohmann::json& rig_in, const nlohmann::json& params,
                          const ProgressFn& progress) {
  if (!params.is_object()) throw SimError("params", "expected an object");
  const auto modes = mode_names();
  if (std::find(modes.begin(), modes.end(), mode) == modes.end())
    throw SimError("mode",
                   "expected sweep, coded_pair, coded_single or diffusion_pair, got \"" + mode + "\"");
  nlohmann::json rig = rig_in;
  if (params.contains("width")) rig["optics"]["width"] = params["width"];
  if (params.contains("height")) rig["optics"]["height"] = params["height"];
  RigOptics optics = rig_optics_from_json(rig);
  SensorModel sensor = sensor_model_from_json(rig);
  if (mode == "diffusion_pair" && !optics.has_diffuser)
    throw SimError("rig.diffuser", "diffusion_pair needs a rig with a \"diffuser\" section");

  // Scene parameters: the rig's "scene" section (when it names this scene), overridden by params.
  nlohmann::json scene_params = nlohmann::json::object();
  if (rig.contains("scene") && rig["scene"].is_object() && rig["scene"].value("name", "") == scene_name)
    scene_params = rig["scene"];
  for (auto it = params.begin(); it != params.end(); ++it) scene_params[it.key()] = it.value();
  Scene scene = make_scene(scene_name, scene_params, optics, {optics.width, optics.height});
  const double near_mm = scene.near_mm, far_mm = scene.far_mm;
  SceneRenderer renderer(std::move(scene), optics, render_settings_from_json(scene_params));
  const Scene& sc = renderer.scene();

  const double full_well_exposure_us = num(scene_params, "full_well_exposure_us", 10000.0);
  if (!(full_well_exposure_us > 0)) throw SimError("full_well_exposure_us", "expected a number > 0");
  ExposureSettings exposure;
  exposure.electrons_per_us = sensor.full_well_e / full_well_exposure_us;
  exposure.model = noise_model_from_string(scene_params.value("noise", std::string("physical")));
  exposure.sigma = num(scene_params, "noise_sigma", -1.0);
  exposure.seed = static_cast<std::uint64_t>(num(scene_params, "seed", 1));
  exposure.gain_db = num(params, "gain_db", 0.0);
  const double frame_rate_hz = num(params, "frame_rate_hz", optics.frame_rate_hz);
  if (!(frame_rate_hz > 0)) throw SimError("frame_rate_hz", "expected a number > 0");
  const double period_us = 1e6 / frame_rate_hz;

  const PlanContext context{params,       optics, exposure, near_mm, far_mm, period_us, full_well_exposure_us,
                            frame_rate_hz};
  const Planned planned_frames = plan_frames(mode, context);
  const std::vector<PlannedFrame>& planned = planned_frames.frames;

  SimulatedSession out;
  out.scene = scene_name;
  out.mode = mode;
  nlohmann::json frames_meta = nlohmann::json::array(), frames_truth = nlohmann::json::array();
  render_frames(renderer, sensor, exposure, optics, planned, period_us, progress, out, frames_meta,
                frames_truth);
  if (mode == "sweep") out.index = in_focus_index(out.blur_px, optics.coc_px);
  const bool per_frame_truth = sc.dynamic() || optics.breathing_per_mm != 0.0;
  out.truth = truth_json(renderer, sensor, exposure, optics, scene_name, mode, near_mm, far_mm,
                         per_frame_truth, !out.diffusion_px.empty(), std::move(frames_truth));
  const nlohmann::json& plan = planned_frames.plan;
  const nlohmann::json& apertures = planned_frames.apertures;
  out.meta = {{"format", "psfcam-session/1"},
              {"session", ""},
              {"mode", mode},
              {"status", "complete"},
              {"status_reason", ""},
              {"created_realtime", utc_now()},
              {"simulated", true},
              {"rig", rig},
              {"plan", plan},
              {"params", params},
              {"counters",
               {{"expected", planned.size()},
                {"acquired", planned.size()},
                {"dropped", 0},
                {"duplicate", 0},
                {"late", 0},
                {"saved", planned.size()}}},
              {"timestamps",
               {{"sensor_timestamp_ns", "simulated camera clock, start of exposure (0 at frame 0)"},
                {"host_monotonic_ns", "simulated: end of exposure + 1 ms readout"},
                {"host_realtime_ns", "simulated: fixed epoch + host_monotonic_ns"}}},
              {"frames", frames_meta}};
  if (!apertures.empty()) out.meta["apertures"] = apertures;
  return out;
}

void write_session(const SimulatedSession& s, const std::filesystem::path& dir) {
  std::error_code ec;
  std::filesystem::create_directories(dir / "truth", ec);
  if (ec) throw SimError("out", "cannot create " + (dir / "truth").string() + ": " + ec.message());
  nlohmann::json meta = s.meta;
  meta["session"] =
      dir.filename().string().empty() ? dir.parent_path().filename().string() : dir.filename().string();
  imageio::write_tiff(dir / "frames.tif", s.frames, "psfcam simulated " + s.mode + " frames");
  imageio::write_tiff(dir / "truth" / "sharp.tif", s.sharp, "sharp radiance");
  imageio::write_tiff(dir / "truth" / "depth.tif", s.depth, s.truth.value("depth_units", std::string("m")));
  imageio::write_tiff(dir / "truth" / "blur.tif", s.blur_px, "signed blur px per frame");
  if (!s.index.empty()) imageio::write_tiff(dir / "truth" / "index.tif", s.index, "in-focus frame index");
  if (!s.diffusion_px.empty())
    imageio::write_tiff(dir / "truth" / "diffusion.tif", s.diffusion_px, "diffusion size px");
  imageio::atomic_write(dir / "truth" / "truth.json", s.truth.dump(2) + "\n");
  imageio::atomic_write(dir / "meta.json", meta.dump(2) + "\n");
}

nlohmann::json simulate_session(const std::string& scene, const std::string& mode, const nlohmann::json& rig,
                                const nlohmann::json& params, const std::filesystem::path& out_dir,
                                const ProgressFn& progress) {
  SimulatedSession s = simulate(scene, mode, rig, params, progress);
  write_session(s, out_dir);
  return {{"dir", out_dir.string()}, {"meta", s.meta}, {"truth", s.truth}};
}

}  // namespace psfcam::sim
