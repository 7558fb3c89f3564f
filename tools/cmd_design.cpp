// `psfcam design dfdiff --fov W×H_mm --distance MM --precision PX_PER_MM [--rig RIG.json]`: what a
// DFD lens would need (EFL, F#, aperture) and what diffuser angle depth from diffusion needs for the
// same depth precision (thesis Table 5.1, §5.4.2–5.4.3).
#include <cmath>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>
#include <numbers>
#include <sstream>

#include "commands.hpp"
#include "psfcam/optics/diffuser.hpp"

namespace psfcam::tools {
namespace {

struct DesignArgs {
  std::string fov;
  double distance_mm = 0.0;
  double precision = 0.0;
  std::string rig;
};

// "225x150", "225×150", "225X150" → {225, 150}
bool parse_fov(const std::string& given, double& w, double& h) {
  // Copied character by character (GCC 12 at -O3 warns falsely on string::replace, -Wrestrict).
  std::string text;
  for (std::size_t i = 0; i < given.size(); ++i) {
    if (given.compare(i, 2, "\xC3\x97") == 0) {
      text += 'x';
      ++i;
    } else {
      text += given[i] == 'X' || given[i] == '*' ? 'x' : given[i];
    }
  }
  const auto x = text.find('x');
  if (x == std::string::npos) return false;
  try {
    std::size_t used = 0;
    w = std::stod(text.substr(0, x), &used);
    if (used != x) return false;
    const std::string rest = text.substr(x + 1);
    h = std::stod(rest, &used);
    return used == rest.size() && w > 0 && h > 0;
  } catch (const std::exception&) {
    return false;
  }
}

// The design request from the arguments, with the sensor it assumes.
struct DesignInput {
  optics::DfdiffDesignRequest req;
  std::string sensor_from = "thesis Table 5.1: Canon EOS 20D, 22.5 x 15 mm, 8 um pixels";
  nlohmann::json rig_lens;  // the rig's focal_length_mm and f_number, when its profile gives both
};

// --rig: the sensor of the rig profile instead of the thesis's, and its lens when it names one.
void read_rig_sensor(const std::string& path, DesignInput& in) {
  std::ifstream file(path);
  if (!file) throw std::invalid_argument("--rig: cannot open " + path);
  nlohmann::json rig;
  try {
    rig = nlohmann::json::parse(file);
  } catch (const std::exception& e) {
    throw std::invalid_argument("--rig: " + path + " is not valid JSON: " + e.what());
  }
  const auto o = rig.value("optics", nlohmann::json::object());
  if (!o.contains("pixel_pitch_um") || !o.contains("width") || !o.contains("height")) {
    throw std::invalid_argument("--rig: optics needs pixel_pitch_um, width and height");
  }
  optics::DfdiffDesignRequest& req = in.req;
  req.pixel_pitch_mm = o["pixel_pitch_um"].get<double>() * 1e-3;
  req.sensor_width_mm = o["width"].get<double>() * req.pixel_pitch_mm;
  req.sensor_height_mm = o["height"].get<double>() * req.pixel_pitch_mm;
  in.sensor_from = path;
  if (o.contains("focal_length_mm") && o.contains("f_number")) {
    in.rig_lens = {{"focal_length_mm", o["focal_length_mm"]}, {"f_number", o["f_number"]}};
  }
}

DesignInput design_input(const DesignArgs& a) {
  DesignInput in;
  if (!parse_fov(a.fov, in.req.fov_width_mm, in.req.fov_height_mm)) {
    throw std::invalid_argument("--fov: expected WIDTHxHEIGHT in mm, e.g. 225x150");
  }
  if (!(a.distance_mm > 0)) throw std::invalid_argument("--distance: expected a positive distance in mm");
  if (!(a.precision > 0))
    throw std::invalid_argument("--precision: expected a positive sensitivity in px/mm");
  in.req.object_distance_mm = a.distance_mm;
  in.req.precision_px_per_mm = a.precision;
  if (!a.rig.empty()) read_rig_sensor(a.rig, in);
  return in;
}

// The design as --json prints it; "rig_lens" says what the rig's own lens gives by DFD.
nlohmann::json design_json(const DesignArgs& a, const DesignInput& in, const optics::DfdiffDesign& d) {
  const optics::DfdiffDesignRequest& req = in.req;
  const double theta_deg = d.dfdiff_angle_rad * 180.0 / std::numbers::pi;
  nlohmann::json out = {
      {"request",
       {{"fov_mm", {req.fov_width_mm, req.fov_height_mm}},
        {"distance_mm", req.object_distance_mm},
        {"precision_px_per_mm", req.precision_px_per_mm}}},
      {"sensor",
       {{"width_mm", req.sensor_width_mm},
        {"height_mm", req.sensor_height_mm},
        {"pixel_pitch_mm", req.pixel_pitch_mm},
        {"from", in.sensor_from}}},
      {"magnification", d.magnification},
      {"dfd", {{"efl_mm", d.efl_mm}, {"f_number", d.dfd_f_number}, {"aperture_mm", d.dfd_aperture_mm}}},
      {"dfdiff",
       {{"angle_deg", theta_deg},
        {"angle_convention", "pillbox half-angle / Gaussian scatter std (small-angle S = m*2*tan(theta))"},
        {"gaussian_fwhm_deg", theta_deg * optics::kGaussianFwhmPerStd},
        {"virtual_f_number", d.dfdiff_virtual_f_number},
        {"any_lens_with_efl_mm", d.efl_mm}}},
      {"relations", "S = m*D/U (DFD, eq 5.1); S = m*2*tan(theta) (DFDiff, eq 5.10); EFL = m*U"}};
  if (!in.rig_lens.is_null()) {
    const double f = in.rig_lens["focal_length_mm"].get<double>();
    const double n = in.rig_lens["f_number"].get<double>();
    const double m_rig = f / a.distance_mm;
    const double s_rig = optics::dfd_depth_sensitivity(f / n, m_rig, a.distance_mm) / req.pixel_pitch_mm;
    out["rig_lens"] = {{"focal_length_mm", f},
                       {"f_number", n},
                       {"dfd_precision_px_per_mm", s_rig},
                       {"meets_precision_with_dfd", s_rig >= a.precision}};
  }
  return out;
}

void print_design(const DesignInput& in, const optics::DfdiffDesign& d, nlohmann::json& out) {
  const optics::DfdiffDesignRequest& req = in.req;
  const double theta_deg = d.dfdiff_angle_rad * 180.0 / std::numbers::pi;
  std::cout << std::fixed << std::setprecision(3);
  std::cout << "FOV " << req.fov_width_mm << " x " << req.fov_height_mm << " mm at " << req.object_distance_mm
            << " mm, precision " << req.precision_px_per_mm << " px/mm (sensor: " << in.sensor_from << ")\n";
  std::cout << "  magnification m = " << d.magnification << ", EFL = " << d.efl_mm << " mm\n";
  std::cout << "  DFD needs:    F/" << d.dfd_f_number << " (aperture D = " << d.dfd_aperture_mm << " mm)\n";
  std::cout << "  DFDiff needs: diffuser theta = " << theta_deg << " deg (Gaussian FWHM "
            << theta_deg * optics::kGaussianFwhmPerStd << " deg) with any lens of that EFL"
            << " (virtual F/" << d.dfdiff_virtual_f_number << ")\n";
  if (out.contains("rig_lens")) {
    std::cout << "  the rig's lens (" << out["rig_lens"]["focal_length_mm"].get<double>() << " mm F/"
              << out["rig_lens"]["f_number"].get<double>() << ") gives "
              << out["rig_lens"]["dfd_precision_px_per_mm"].get<double>() << " px/mm by DFD\n";
  }
}

void run(const DesignArgs& a, const GlobalOptions& opts, int& exit_code) {
  try {
    const DesignInput in = design_input(a);
    const optics::DfdiffDesign d = optics::design_dfdiff(in.req);
    nlohmann::json out = design_json(a, in, d);
    if (opts.json) {
      std::cout << out.dump() << "\n";
    } else {
      print_design(in, d, out);
    }
    exit_code = kExitOk;
  } catch (const std::invalid_argument& e) {
    if (opts.json) std::cout << nlohmann::json{{"error", e.what()}}.dump() << "\n";
    std::cerr << "psfcam design dfdiff: " << e.what() << "\n";
    exit_code = kExitUsage;
  } catch (const std::exception& e) {
    std::cerr << "psfcam design dfdiff: " << e.what() << "\n";
    exit_code = kExitFailure;
  }
}

const CommandRegistrar kDesignDfdiff("design dfdiff", [](CLI::App& parent, const GlobalOptions& opts,
                                                         int& exit_code) {
  auto a = std::make_shared<DesignArgs>();
  CLI::App* sub = parent.add_subcommand(
      "dfdiff", "lens a DFD system needs vs diffuser angle depth from diffusion needs (thesis Table 5.1)");
  sub->add_option("--fov", a->fov, "object size to cover, WIDTHxHEIGHT mm (e.g. 225x150)")->required();
  sub->add_option("--distance", a->distance_mm, "object distance U (mm)")->required();
  sub->add_option("--precision", a->precision, "wanted depth sensitivity (px of blur per mm of depth)")
      ->required();
  sub->add_option("--rig", a->rig, "rig profile JSON: its sensor instead of the thesis's Canon 20D");
  sub->callback([a, &opts, &exit_code] { run(*a, opts, exit_code); });
});

}  // namespace
}  // namespace psfcam::tools
