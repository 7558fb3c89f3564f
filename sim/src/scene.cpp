#include "psfcam/sim/scene.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <opencv2/imgproc.hpp>

#include "psfcam/sim/psf.hpp"
#include "psfcam/sim/texture.hpp"

namespace psfcam::sim {
namespace {

double param_number(const nlohmann::json& p, const char* key, double fallback) {
  if (!p.contains(key)) return fallback;
  if (!p[key].is_number()) throw SimError(std::string("scene.") + key, "expected a number");
  return p[key].get<double>();
}

std::string param_string(const nlohmann::json& p, const char* key, const std::string& fallback) {
  if (!p.contains(key)) return fallback;
  if (!p[key].is_string()) throw SimError(std::string("scene.") + key, "expected a string");
  return p[key].get<std::string>();
}

cv::Mat make_texture(const std::string& kind, cv::Size size, std::uint64_t seed) {
  if (kind == "strong") return strong_texture(size, seed);
  if (kind == "weak" || kind == "wood") return weak_wood_texture(size, seed);
  if (kind == "pink") return pink_noise_texture(size, seed);
  return texture_from_file(kind, size);
}

Layer constant_layer(const std::string& name, cv::Mat radiance, cv::Mat alpha, double depth_mm) {
  Layer l;
  l.name = name;
  l.radiance = std::move(radiance);
  l.alpha = std::move(alpha);
  l.constant_depth_mm = depth_mm;
  return l;
}

cv::Mat full_alpha(cv::Size canvas) { return cv::Mat(canvas, CV_32F, cv::Scalar(1.0f)); }

// Anti-aliased coverage of a disk (1-px linear ramp across the rim).
cv::Mat disk_alpha(cv::Size canvas, cv::Point2d centre, double radius) {
  cv::Mat a(canvas, CV_32F);
  for (int y = 0; y < canvas.height; ++y) {
    auto* row = a.ptr<float>(y);
    for (int x = 0; x < canvas.width; ++x) {
      const double d = std::hypot(x - centre.x, y - centre.y);
      row[x] = static_cast<float>(std::clamp(radius - d + 0.5, 0.0, 1.0));
    }
  }
  return a;
}

// Largest blur half-size (px) the rig can produce for depths in [near, far] over its focus travel
// when focused anywhere in that range, plus the largest diffusion kernel reach. (Focusing outside
// the scene is still rendered; only a border of the frame then misses light from beyond the canvas.)
int blur_margin_px(const RigOptics& o, double near_mm, double far_mm, bool diffusion) {
  std::vector<double> positions = {
      o.position_for_lens_sensor_mm(image_distance_mm(o.focal_length_mm, near_mm)),
      o.position_for_lens_sensor_mm(image_distance_mm(o.focal_length_mm, far_mm))};
  double b = 0.0;
  for (double p : positions)
    for (double z : {near_mm, far_mm}) {
      try {
        b = std::max(b, std::abs(signed_blur_px(o, p, z)));
      } catch (const SimError&) {
      }
    }
  double reach = std::min(b, 400.0) / 2.0 + 2.0;
  if (diffusion && o.has_diffuser) {
    const double r = diffusion_radius_px(o, image_distance_mm(o.focal_length_mm, near_mm),
                                         std::max(0.0, far_mm - o.diffuser_distance_mm), 0.9);
    reach += (o.diffuser_profile == DiffuserProfile::gaussian ? 4.0 : 1.0) * r;
  }
  return static_cast<int>(std::ceil(reach));
}

struct Builder {
  std::string name;
  nlohmann::json p;
  const RigOptics& o;
  cv::Size frame;
  Scene s;
  std::uint64_t seed;

  cv::Size canvas() const { return s.canvas_size(); }
  // Frame pixel (x, y) → canvas pixel.
  double cx(double x) const { return x + s.margin_px; }
  double cy(double y) const { return y + s.margin_px; }
  // A layer's texture; scene parameter "contrast" scales its deviations about its mean (1 = as made).
  cv::Mat texture(const std::string& fallback, std::uint64_t salt) const {
    cv::Mat t = make_texture(param_string(p, "texture", fallback), canvas(), seed * 1000003ULL + salt);
    const double c = param_number(p, "contrast", 1.0);
    if (!(c >= 0.0)) throw SimError("scene.contrast", "expected a number >= 0");
    if (c != 1.0) {
      const double mean = cv::mean(t)[0];
      t.convertTo(t, CV_32F, c, (1.0 - c) * mean);
    }
    return t;
  }
};

// Thesis §4.4.1: fronto-parallel steps from near (left) to far (right), even in depth.
void build_staircase(Builder& b) {
  const int steps = static_cast<int>(param_number(b.p, "steps", 8));
  if (steps < 2) throw SimError("scene.steps", "expected at least 2 steps");
  const cv::Mat tex = b.texture("strong", 1);
  for (int i = steps - 1; i >= 0; --i) {
    const double depth = b.s.near_mm + (b.s.far_mm - b.s.near_mm) * i / (steps - 1);
    cv::Mat alpha(b.canvas(), CV_32F, cv::Scalar(0.0f));
    const int end = i == steps - 1 ? b.canvas().width
                                   : static_cast<int>(std::lround(b.cx(b.frame.width * (i + 1.0) / steps)));
    alpha(cv::Rect(0, 0, end, b.canvas().height)).setTo(1.0f);
    b.s.layers.push_back(constant_layer("step" + std::to_string(i), tex, alpha, depth));
  }
}

// A plane tilted about the vertical axis: inverse depth is linear in x (a plane's 1/z is affine in
// image coordinates), near at the left edge, far at the right edge of the frame.
void build_tilted_plane(Builder& b) {
  Layer l;
  l.name = "plane";
  l.radiance = b.texture("pink", 2);
  l.alpha = full_alpha(b.canvas());
  l.depth_mm = cv::Mat(b.canvas(), CV_32F);
  const double qn = 1.0 / b.s.near_mm, qf = 1.0 / b.s.far_mm;
  for (int x = 0; x < b.canvas().width; ++x) {
    const double t = (x - b.s.margin_px) / std::max(1.0, b.frame.width - 1.0);
    const double q = std::max(qn + (qf - qn) * t, 0.25 * qf);
    l.depth_mm.col(x).setTo(static_cast<float>(1.0 / q));
  }
  b.s.layers.push_back(std::move(l));
}

void build_plane(Builder& b, bool flat) {
  const double depth = param_number(b.p, "depth_m", -1) > 0 ? param_number(b.p, "depth_m", 1) * 1000.0
                                                            : 2.0 / (1.0 / b.s.near_mm + 1.0 / b.s.far_mm);
  b.s.near_mm = b.s.far_mm = depth;
  cv::Mat rad =
      flat ? cv::Mat(b.canvas(), CV_32F, cv::Scalar(param_number(b.p, "level", 0.5))) : b.texture("pink", 3);
  b.s.layers.push_back(constant_layer(flat ? "flat" : "plane", rad, full_alpha(b.canvas()), depth));
}

bool cards_behind_diffuser(const RigOptics& o) { return o.has_diffuser; }

double diffuser_distance(const Builder& b, double fallback_mm) {
  if (b.p.contains("diffuser_distance_mm")) return param_number(b.p, "diffuser_distance_mm", fallback_mm);
  return b.o.has_diffuser ? b.o.diffuser_distance_mm : fallback_mm;
}

// Thesis ch. 5: five playing cards 0.29 mm thick stacked behind the diffuser (500 mm for the 50 mm
// rig). Card 0 is the bottom (farthest) card and covers everything; each card above is shifted
// towards the lower right, so the visible parts are L-shaped bands. On a rig without a diffuser
// (a focal-sweep rig) the same stack is spread evenly over the scene's depth range (near_m to
// far_m): fronto-parallel cards whose edges are occlusion edges in both directions.
void build_cards(Builder& b) {
  const int cards = static_cast<int>(param_number(b.p, "cards", 5));
  if (cards < 1) throw SimError("scene.cards", "expected at least 1 card");
  double step = 0.0;
  if (cards_behind_diffuser(b.o)) {
    step = param_number(b.p, "step_mm", 0.29);
    const double gap = param_number(b.p, "gap_mm", 1.0);  // diffuser to the top card
    const double u = diffuser_distance(b, 500.0 * b.o.focal_length_mm / 50.0);
    b.s.relative_to_diffuser = true;
    b.s.diffuser_distance_mm = u;
    b.s.near_mm = u + gap;
    b.s.far_mm = u + gap + (cards - 1) * step;
  } else if (cards > 1) {
    step = (b.s.far_mm - b.s.near_mm) / (cards - 1);
  }
  for (int i = 0; i < cards; ++i) {
    cv::Mat alpha(b.canvas(), CV_32F, cv::Scalar(0.0f));
    const int x0 = i == 0 ? 0 : static_cast<int>(b.cx(b.frame.width * i / (cards + 1.0)));
    const int y0 = i == 0 ? 0 : static_cast<int>(b.cy(b.frame.height * i / (cards + 1.0)));
    alpha(cv::Rect(x0, y0, b.canvas().width - x0, b.canvas().height - y0)).setTo(1.0f);
    b.s.layers.push_back(constant_layer("card" + std::to_string(i),
                                        b.texture("strong", 10 + static_cast<std::uint64_t>(i)), alpha,
                                        b.s.far_mm - i * step));
  }
}

// Thesis ch. 5: a 4 mm relief (sculpture) at 300 mm (28.8 mm f/4.5 camera, 5° diffuser): smooth
// random bumps rising up to relief_mm towards the camera from a back plane.
void build_relief(Builder& b) {
  const double relief = param_number(b.p, "relief_mm", 4.0);
  const double gap = param_number(b.p, "gap_mm", 1.0);
  const double u = diffuser_distance(b, 300.0 * b.o.focal_length_mm / 28.8);
  b.s.relative_to_diffuser = true;
  b.s.diffuser_distance_mm = u;
  const double back = u + gap + relief;
  cv::Mat h(b.canvas(), CV_32F, cv::Scalar(0.0f));
  cv::RNG rng(b.seed * 7919ULL + 5);
  const int bumps = static_cast<int>(param_number(b.p, "bumps", 12));
  const double scale = std::min(b.frame.width, b.frame.height);
  for (int k = 0; k < bumps; ++k) {
    const double x = b.cx(rng.uniform(0.1, 0.9) * b.frame.width),
                 y = b.cy(rng.uniform(0.1, 0.9) * b.frame.height);
    const double sigma = rng.uniform(0.06, 0.18) * scale, amp = rng.uniform(0.4, 1.0);
    for (int r = 0; r < h.rows; ++r) {
      auto* row = h.ptr<float>(r);
      for (int c = 0; c < h.cols; ++c)
        row[c] += static_cast<float>(
            amp * std::exp(-((c - x) * (c - x) + (r - y) * (r - y)) / (2 * sigma * sigma)));
    }
  }
  double hmax;
  cv::minMaxLoc(h, nullptr, &hmax);
  Layer l;
  l.name = "relief";
  l.radiance = b.texture("strong", 20);
  l.alpha = full_alpha(b.canvas());
  h.convertTo(l.depth_mm, CV_32F, -relief / std::max(1e-9, hmax), back);
  b.s.near_mm = back - relief;
  b.s.far_mm = back;
  b.s.layers.push_back(std::move(l));
}

// Fig. 6.1: balls moving in the image and in depth in front of a textured far wall.
void build_balls(Builder& b) {
  const cv::Mat wall = b.texture("pink", 30);
  b.s.layers.push_back(constant_layer("wall", wall, full_alpha(b.canvas()), b.s.far_mm));
  const int balls = static_cast<int>(param_number(b.p, "balls", 3));
  const double speed = param_number(b.p, "speed_px_per_frame", 2.0);
  const double dspeed = param_number(b.p, "depth_speed_mm_per_frame", (b.s.far_mm - b.s.near_mm) / 200.0);
  cv::RNG rng(b.seed * 104729ULL + 31);
  std::vector<Layer> ball_layers;
  for (int k = 0; k < balls; ++k) {
    const double t = balls == 1 ? 0.0 : k / (balls - 1.0);
    // Even in inverse depth between near and 80 % of the way to the wall.
    const double q = 1.0 / b.s.near_mm + t * 0.8 * (1.0 / b.s.far_mm - 1.0 / b.s.near_mm);
    const double radius = std::min(b.frame.width, b.frame.height) * rng.uniform(0.08, 0.14);
    const cv::Point2d centre(b.cx(b.frame.width * (0.2 + 0.6 * (k + 0.5) / balls)),
                             b.cy(b.frame.height * rng.uniform(0.3, 0.7)));
    Layer l;
    l.name = "ball" + std::to_string(k);
    l.alpha = disk_alpha(b.canvas(), centre, radius);
    const cv::Mat tex =
        make_texture("strong", b.canvas(), b.seed * 31ULL + 40 + static_cast<std::uint64_t>(k));
    // Lambertian shading under a light from the upper left.
    l.radiance = cv::Mat(b.canvas(), CV_32F, cv::Scalar(0.0f));
    for (int y = 0; y < b.canvas().height; ++y)
      for (int x = 0; x < b.canvas().width; ++x) {
        const double nx = (x - centre.x) / radius, ny = (y - centre.y) / radius, rr = nx * nx + ny * ny;
        if (rr > 1.2) continue;
        const double nz = std::sqrt(std::max(0.0, 1.0 - std::min(rr, 1.0)));
        const double shade = 0.35 + 0.65 * std::max(0.0, (-0.4 * nx - 0.4 * ny + 0.82 * nz));
        l.radiance.at<float>(y, x) = static_cast<float>(tex.at<float>(y, x) * shade + 0.1);
      }
    l.constant_depth_mm = 1.0 / q;
    const double angle = rng.uniform(0.0, 2.0 * std::numbers::pi);
    l.velocity_px_per_frame = {speed * std::cos(angle), speed * std::sin(angle)};
    l.depth_velocity_mm_per_frame = (k % 2 == 0 ? 1.0 : -1.0) * dspeed;
    ball_layers.push_back(std::move(l));
  }
  // Far to near.
  std::sort(ball_layers.begin(), ball_layers.end(),
            [](const Layer& a, const Layer& c) { return a.constant_depth_mm > c.constant_depth_mm; });
  for (auto& l : ball_layers) b.s.layers.push_back(std::move(l));
}

// A textureless wall (uniform grey with a sharp-edged dark band) and a uniform panel nearer the camera.
void build_wall(Builder& b) {
  cv::Mat wall(b.canvas(), CV_32F, cv::Scalar(param_number(b.p, "wall_level", 0.55)));
  wall(cv::Rect(0, static_cast<int>(b.cy(b.frame.height * 0.7)), b.canvas().width,
                std::max(1, b.frame.height / 12)))
      .setTo(0.15f);
  b.s.layers.push_back(constant_layer("wall", wall, full_alpha(b.canvas()), b.s.far_mm));
  cv::Mat panel_alpha(b.canvas(), CV_32F, cv::Scalar(0.0f));
  panel_alpha(cv::Rect(static_cast<int>(b.cx(b.frame.width * 0.25)),
                       static_cast<int>(b.cy(b.frame.height * 0.2)), b.frame.width / 3, b.frame.height / 2))
      .setTo(1.0f);
  cv::Mat panel(b.canvas(), CV_32F, cv::Scalar(param_number(b.p, "panel_level", 0.3)));
  b.s.layers.push_back(constant_layer("panel", panel, panel_alpha, b.s.near_mm));
}

// Bright highlights on a dark far background with a textured card in front (halo / shine-through).
void build_highlights(Builder& b) {
  PinkTextureParams dark;
  dark.mean = 0.04;
  dark.contrast_std = 0.015;
  dark.min_value = 0.0;
  cv::Mat bg = pink_noise_texture(b.canvas(), b.seed * 13ULL + 50, dark);
  cv::RNG rng(b.seed * 7ULL + 51);
  const int spots = static_cast<int>(param_number(b.p, "highlights", 40));
  const double peak = param_number(b.p, "highlight_radiance", 6.0);
  for (int k = 0; k < spots; ++k) {
    const cv::Point2d c(b.cx(rng.uniform(0.0, 1.0) * b.frame.width),
                        b.cy(rng.uniform(0.0, 1.0) * b.frame.height));
    const double r = rng.uniform(1.0, 3.0);
    const int x0 = std::max(0, static_cast<int>(c.x - r - 2)),
              x1 = std::min(bg.cols - 1, static_cast<int>(c.x + r + 2));
    const int y0 = std::max(0, static_cast<int>(c.y - r - 2)),
              y1 = std::min(bg.rows - 1, static_cast<int>(c.y + r + 2));
    const double level = peak * rng.uniform(0.5, 1.0);
    for (int y = y0; y <= y1; ++y)
      for (int x = x0; x <= x1; ++x) {
        const double cover = std::clamp(r - std::hypot(x - c.x, y - c.y) + 0.5, 0.0, 1.0);
        bg.at<float>(y, x) = static_cast<float>(bg.at<float>(y, x) * (1 - cover) + level * cover);
      }
  }
  b.s.layers.push_back(constant_layer("background", bg, full_alpha(b.canvas()), b.s.far_mm));
  cv::Mat card_alpha(b.canvas(), CV_32F, cv::Scalar(0.0f));
  card_alpha(cv::Rect(static_cast<int>(b.cx(b.frame.width * 0.3)),
                      static_cast<int>(b.cy(b.frame.height * 0.3)), b.frame.width * 2 / 5,
                      b.frame.height * 2 / 5))
      .setTo(1.0f);
  b.s.layers.push_back(constant_layer("card", b.texture("strong", 52), card_alpha, b.s.near_mm));
}

}  // namespace

std::vector<std::string> scene_names() {
  return {"staircase", "tilted_plane", "plane", "flat", "cards", "relief", "balls", "wall", "highlights"};
}

std::pair<double, double> default_depth_range_mm(const std::string& name, const RigOptics& o) {
  const double k = o.focal_length_mm / 50.0;
  if (name == "balls" || name == "highlights") return {800.0 * k, 3000.0 * k};
  if (name == "wall") return {800.0 * k, 1800.0 * k};
  return {800.0 * k, 1800.0 * k};
}

bool Scene::dynamic() const {
  if (shake.active()) return true;
  return std::any_of(layers.begin(), layers.end(), [](const Layer& l) { return l.moves(); });
}

cv::Matx23d Scene::shake_transform(std::uint64_t frame_index) const {
  if (!shake.active() || frame_index == 0) return cv::Matx23d(1, 0, 0, 0, 1, 0);
  // Random walk from frame 0; each step drawn from its own (seed, frame) stream so the transform
  // of a frame does not depend on which other frames were rendered.
  double dx = 0, dy = 0, rot = 0;
  for (std::uint64_t i = 1; i <= frame_index; ++i) {
    cv::RNG rng(seed * 0x100000001b3ULL + i * 0x9e3779b97f4a7c15ULL + 77);
    dx += rng.gaussian(shake.translation_px);
    dy += rng.gaussian(shake.translation_px);
    rot += rng.gaussian(shake.rotation_deg);
  }
  const cv::Point2f centre(static_cast<float>(frame_size.width / 2.0 + margin_px),
                           static_cast<float>(frame_size.height / 2.0 + margin_px));
  cv::Mat m = cv::getRotationMatrix2D(centre, rot, 1.0);
  m.at<double>(0, 2) += dx;
  m.at<double>(1, 2) += dy;
  return cv::Matx23d(m);
}

Scene make_scene(const std::string& name, const nlohmann::json& params, const RigOptics& optics,
                 cv::Size frame_size) {
  if (!params.is_object()) throw SimError("scene", "expected an object of scene parameters");
  Builder b{name, params, optics, frame_size, Scene{}, 0};
  b.seed = static_cast<std::uint64_t>(param_number(params, "seed", 1));
  b.s.name = name;
  b.s.frame_size = frame_size;
  b.s.seed = b.seed;
  auto [near_mm, far_mm] = default_depth_range_mm(name, optics);
  near_mm = param_number(params, "near_m", near_mm / 1000.0) * 1000.0;
  far_mm = param_number(params, "far_m", far_mm / 1000.0) * 1000.0;
  if (!(near_mm > optics.focal_length_mm * 1.01))
    throw SimError("scene.near_m", "expected a depth beyond the focal length");
  if (!(far_mm >= near_mm)) throw SimError("scene.far_m", "expected far_m >= near_m");
  b.s.near_mm = near_mm;
  b.s.far_mm = far_mm;
  b.s.shake.translation_px = param_number(params, "shake_px", 0.0);
  b.s.shake.rotation_deg = param_number(params, "shake_deg", 0.0);
  const bool diffusion = (name == "cards" && cards_behind_diffuser(optics)) || name == "relief";
  double margin_near = near_mm, margin_far = far_mm;
  if (diffusion) {
    // Bounds of the stacked cards / relief behind the diffuser (their builders set the exact range).
    const double u =
        diffuser_distance(b, (name == "cards" ? 500.0 / 50.0 : 300.0 / 28.8) * optics.focal_length_mm);
    margin_near = u + param_number(params, "gap_mm", 1.0);
    margin_far = margin_near +
                 std::max(param_number(params, "relief_mm", 4.0), 5 * param_number(params, "step_mm", 0.29));
  }
  int margin = blur_margin_px(optics, margin_near, margin_far, diffusion);
  margin += static_cast<int>(std::ceil(4.0 * b.s.shake.translation_px + 2.0));
  b.s.margin_px = static_cast<int>(param_number(params, "margin_px", std::min(margin, 320)));
  if (b.s.margin_px < 0) throw SimError("scene.margin_px", "expected a number >= 0");

  if (name == "staircase")
    build_staircase(b);
  else if (name == "tilted_plane")
    build_tilted_plane(b);
  else if (name == "plane")
    build_plane(b, false);
  else if (name == "flat")
    build_plane(b, true);
  else if (name == "cards")
    build_cards(b);
  else if (name == "relief")
    build_relief(b);
  else if (name == "balls")
    build_balls(b);
  else if (name == "wall")
    build_wall(b);
  else if (name == "highlights")
    build_highlights(b);
  else {
    std::string list;
    for (const auto& n : scene_names()) list += (list.empty() ? "" : ", ") + n;
    throw SimError("scene", "unknown scene \"" + name + "\" (built-in: " + list + ")");
  }
  b.s.params = params;
  b.s.params["seed"] = b.seed;
  b.s.params["near_m"] = b.s.near_mm / 1000.0;
  b.s.params["far_m"] = b.s.far_mm / 1000.0;
  return std::move(b.s);
}

}  // namespace psfcam::sim
