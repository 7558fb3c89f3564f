#include "psfcam/pipeline/coded/prior_fit.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <optional>
#include <stdexcept>
#include <string>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::coded {

namespace {
constexpr int kFitRings = 8;

// BIC of a log-log fit with k parameters over n rings: n·ln(mean squared residual) + k·ln n (the
// residual's scale unknown: natural spectra depart from a power law by more than the rings' own
// scatter, so the fit's residual is the noise the criterion weighs).
double log_fit_bic(const optics::PriorFit& fit, int k) {
  const double n = fit.bins_used;
  const double msr = std::max(fit.rms_log_residual * fit.rms_log_residual, 1e-12);
  return n * std::log(msr) + k * std::log(n);
}

// Held α against free α on the same rings (AlphaFit::kByBic); `ratio` = band_hi / band_lo.
AlphaDecision choose_alpha(const optics::PowerSpectrumRings& rings, const optics::PowerLawFitOptions& options,
                           const optics::PriorFit& held, AlphaFit mode, double ratio) {
  AlphaDecision d;
  d.held_alpha = *options.fixed_alpha;
  d.band_octaves = std::log2(ratio);
  if (mode == AlphaFit::kHeld) {
    d.why = "prior_alpha given: the exponent held";
    return d;
  }
  if (d.band_octaves < kMinAlphaFitOctaves || held.bins_used < 4) {
    d.why = "the fit band spans under two octaves or under four rings: too narrow to pin a slope";
    return d;
  }
  optics::PowerLawFitOptions free_options = options;
  free_options.fixed_alpha.reset();
  const optics::PriorFit free = optics::fit_power_law(rings, free_options);
  d.considered = true;
  d.free_alpha = free.prior.alpha;
  d.bic_held = log_fit_bic(held, 1);
  d.bic_free = log_fit_bic(free, 2);
  if (!(free.prior.alpha >= kMinFittedAlpha && free.prior.alpha <= kMaxFittedAlpha)) {
    d.why = "the free exponent lies outside a natural image's 1–3.5: held";
  } else if (d.bic_free < d.bic_held) {
    d.fitted = true;
    d.why = "the free exponent lowers the BIC: fitted";
  } else {
    d.why = "the free exponent does not pay for its parameter (BIC): held";
  }
  return d;
}

// A parameter that is "auto" (nullopt) or a number, given as a number or a numeric string.
std::optional<double> auto_or_number(const nlohmann::json& v, const std::string& field) {
  if (v.is_string() && v.get<std::string>() == "auto") return std::nullopt;
  if (v.is_number()) return v.get<double>();
  if (v.is_string()) {
    try {
      std::size_t used = 0;
      const double x = std::stod(v.get<std::string>(), &used);
      if (used == v.get<std::string>().size()) return x;
    } catch (const std::exception&) {
    }
  }
  throw PipelineError(field, "expected auto or a number");
}
}  // namespace

nlohmann::json AlphaDecision::to_json() const {
  nlohmann::json j = {{"considered", considered},
                      {"fitted", fitted},
                      {"held_alpha", held_alpha},
                      {"band_octaves", band_octaves},
                      {"why", why}};
  if (considered) {
    j["free_alpha"] = free_alpha;
    j["bic_held"] = bic_held;
    j["bic_free"] = bic_free;
  }
  return j;
}

nlohmann::json ImagePriorFit::to_json() const {
  return {{"scale", prior.scale},
          {"alpha", prior.alpha},
          {"alpha_fitted", alpha.fitted},
          {"alpha_decision", alpha.to_json()},
          {"held_scale", held.scale},
          {"band_cycles_per_px", {band_lo, band_hi}},
          {"flat_otf_frequency",
           std::isfinite(flat_frequency) ? nlohmann::json(flat_frequency) : nlohmann::json("inf")},
          {"band_widened", band_widened},
          {"noise_power", noise_power},
          {"rings_used", rings_used},
          {"rms_log_residual", rms_log_residual}};
}

double flat_otf_frequency(const cv::Mat& psf, double loss) {
  CV_Assert(psf.type() == CV_32FC1 || psf.type() == CV_64FC1);
  cv::Mat k;
  psf.convertTo(k, CV_64F);
  const double total = cv::sum(k)[0];
  if (!(total > 0)) throw std::invalid_argument("flat_otf_frequency: the PSF has no weight");
  double mx = 0, my = 0, mxx = 0, myy = 0;
  for (int y = 0; y < k.rows; ++y)
    for (int x = 0; x < k.cols; ++x) {
      const double w = k.at<double>(y, x) / total;
      mx += w * x, my += w * y, mxx += w * x * x, myy += w * y * y;
    }
  const double spread = (mxx - mx * mx) + (myy - my * my);
  if (!(spread > 0)) return std::numeric_limits<double>::infinity();
  return std::sqrt(loss / (2.0 * std::numbers::pi * std::numbers::pi * spread));
}

ImagePriorFit fit_prior_from_spectrum(const cv::Mat& spectrum, int rows, int cols, cv::Size image_size,
                                      double window_energy, double sigma, double band_hi, double alpha,
                                      AlphaFit alpha_fit) {
  if (spectrum.type() != CV_32FC2 || spectrum.rows != rows || spectrum.cols != cols / 2 + 1)
    throw std::invalid_argument(
        "fit_prior_from_spectrum: expected a rows x (cols/2+1) CV_32FC2 half spectrum");
  if (!(window_energy > 0) || image_size.width < 16 || image_size.height < 16)
    throw std::invalid_argument(
        "fit_prior_from_spectrum: expected an image of at least 16x16 and a window energy > 0");
  ImagePriorFit out;
  // below 2 cycles per image side the window's leakage and the few bins make the rings unreliable
  out.band_lo = 2.0 / std::min(image_size.width, image_size.height);
  out.flat_frequency = band_hi;
  out.band_hi = std::min(band_hi, 0.4);
  if (!(out.band_hi >= 2.0 * out.band_lo)) {
    out.band_hi = 2.0 * out.band_lo;
    out.band_widened = true;
  }
  optics::PowerSpectrumRings rings(out.band_lo, out.band_hi, kFitRings);
  // only the rows and columns with |f| < band_hi: a few percent of the spectrum
  const int ry = std::min(rows / 2, static_cast<int>(std::ceil(out.band_hi * rows)));
  const int rx = std::min(cols / 2, static_cast<int>(std::ceil(out.band_hi * cols)));
  auto add_row = [&](int y) {
    const double fy = (y <= rows / 2 ? y : y - rows) / static_cast<double>(rows);
    const auto* f = spectrum.ptr<cv::Vec2f>(y);
    for (int x = 0; x <= rx; ++x) {
      const double fx = x / static_cast<double>(cols);
      // a half-spectrum column stands for itself and its mirror, except DC and Nyquist
      const double multiplicity = (x == 0 || (cols % 2 == 0 && x == cols / 2)) ? 1.0 : 2.0;
      const double power = double(f[x][0]) * f[x][0] + double(f[x][1]) * f[x][1];
      rings.add(std::hypot(fx, fy), power / window_energy, multiplicity);
    }
  };
  for (int y = 0; y <= ry; ++y) add_row(y);
  for (int y = std::max(ry + 1, rows - ry); y < rows; ++y) add_row(y);
  out.noise_power = sigma * sigma;
  optics::PowerLawFitOptions options;
  options.noise_power = out.noise_power;
  options.fixed_alpha = alpha;
  const optics::PriorFit held = optics::fit_power_law(rings, options);
  out.alpha = choose_alpha(rings, options, held, alpha_fit, out.band_hi / out.band_lo);
  const optics::PriorFit fit =
      out.alpha.fitted ? optics::fit_power_law(rings, {out.noise_power, std::nullopt}) : held;
  out.prior = fit.prior;
  out.held = held.prior;
  out.rings_used = fit.bins_used;
  out.rms_log_residual = fit.rms_log_residual;
  return out;
}

PriorChoice prior_choice(const nlohmann::json& p) {
  PriorChoice c;
  if (p.contains("prior_scale") && !p["prior_scale"].is_null()) {
    const std::optional<double> scale = auto_or_number(p["prior_scale"], "params.prior_scale");
    if (scale && !(*scale >= 1e-9 && *scale <= 1.0))
      throw PipelineError("params.prior_scale", "expected auto or a value in [1e-9, 1]");
    c.fit = !scale;
    if (scale) c.scale = *scale;
  }
  if (p.contains("prior_alpha") && !p["prior_alpha"].is_null()) {
    const std::optional<double> alpha = auto_or_number(p["prior_alpha"], "params.prior_alpha");
    if (alpha && !(*alpha >= 0.5 && *alpha <= 4.0))
      throw PipelineError("params.prior_alpha", "expected auto or a value in [0.5, 4]");
    c.alpha_fit = alpha ? AlphaFit::kHeld : AlphaFit::kByBic;
    if (alpha) c.alpha = *alpha;
  }
  return c;
}

nlohmann::json prior_report(const PriorChoice& choice, const NaturalImagePrior& used, bool fitted,
                            const nlohmann::json& fit_details, const NaturalImagePrior* image) {
  nlohmann::json r = {
      {"source", fitted ? "fitted" : (choice.fit ? "fixed: the fit failed" : "fixed")},
      {"parameter", choice.fit ? nlohmann::json("auto") : nlohmann::json(choice.scale)},
      {"alpha_parameter",
       choice.alpha_fit == AlphaFit::kByBic ? nlohmann::json("auto") : nlohmann::json(choice.alpha)},
      {"scale", used.scale},
      {"alpha", used.alpha}};
  if (choice.fit) r["fit"] = fit_details;
  if (image) {
    r["image_scale"] = image->scale;
    r["image_alpha"] = image->alpha;
  }
  return r;
}

namespace {
// The exponent's decision of the fit the run used (the pair's "used" image, or the single fit).
nlohmann::json used_alpha_decision(const nlohmann::json& fit) {
  if (!fit.is_object()) return nullptr;
  if (fit.contains("alpha_decision")) return fit["alpha_decision"];
  const std::string used = fit.value("used", "");
  if (fit.contains(used) && fit[used].is_object() && fit[used].contains("alpha_decision"))
    return fit[used]["alpha_decision"];
  return nullptr;
}
}  // namespace

nlohmann::json prior_decision(const nlohmann::json& prior) {
  const nlohmann::json fit = prior.value("fit", nlohmann::json::object());
  nlohmann::json measured = {{"source", prior.value("source", "")}};
  if (fit.is_object())
    for (const char* key : {"rms_log_residual", "band_cycles_per_px", "rings_used", "band_widened"})
      if (fit.contains(key)) measured[key] = fit[key];
  const nlohmann::json alpha = used_alpha_decision(fit);
  if (!alpha.is_null()) measured["alpha"] = alpha;
  const bool split = prior.contains("image_alpha");
  const std::string criterion =
      prior.value("source", "") == "fitted"
          ? std::string(
                "prior_scale=auto: the scale fitted to the image's power over the band where the "
                "largest blur's OTF stays flat; the exponent held at prior_alpha or, with "
                "prior_alpha=auto, fitted where the BIC over the band's rings favours it (bands of "
                "two octaves or more)") +
                (split ? "; the depth search holds it, the all-in-focus image takes the fitted one" : "")
          : "prior_scale given, or the fit failed: the scale as given";
  nlohmann::json chosen = {{"scale", prior.value("scale", 0.0)}, {"alpha", prior.value("alpha", 2.0)}};
  if (split) {
    chosen["image_scale"] = prior["image_scale"];
    chosen["image_alpha"] = prior["image_alpha"];
  }
  return model_decision("prior", chosen, criterion, measured);
}

}  // namespace psfcam::pipeline::coded
