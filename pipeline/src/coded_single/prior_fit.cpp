#include "psfcam/pipeline/coded/prior_fit.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <stdexcept>
#include <string>

#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline::coded {

namespace {
constexpr int kFitRings = 8;
}

nlohmann::json ImagePriorFit::to_json() const {
  return {{"scale", prior.scale},
          {"alpha", prior.alpha},
          {"alpha_fitted", false},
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
                                      double window_energy, double sigma, double band_hi, double alpha) {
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
  const optics::PriorFit fit = optics::fit_power_law(rings, options);
  out.prior = fit.prior;
  out.rings_used = fit.bins_used;
  out.rms_log_residual = fit.rms_log_residual;
  return out;
}

PriorChoice prior_choice(const nlohmann::json& p) {
  PriorChoice c;
  if (!p.contains("prior_scale") || p["prior_scale"].is_null()) return c;
  const nlohmann::json& v = p["prior_scale"];
  double scale = 0;
  if (v.is_string() && v.get<std::string>() == "auto") {
    c.fit = true;
    return c;
  }
  if (v.is_number()) {
    scale = v.get<double>();
  } else if (v.is_string()) {
    try {
      std::size_t used = 0;
      scale = std::stod(v.get<std::string>(), &used);
      if (used != v.get<std::string>().size()) throw std::invalid_argument("trailing characters");
    } catch (const std::exception&) {
      throw PipelineError("params.prior_scale", "expected auto or a number");
    }
  } else {
    throw PipelineError("params.prior_scale", "expected auto or a number");
  }
  if (!(scale >= 1e-9 && scale <= 1.0))
    throw PipelineError("params.prior_scale", "expected auto or a value in [1e-9, 1]");
  c.fit = false;
  c.scale = scale;
  return c;
}

nlohmann::json prior_report(const PriorChoice& choice, const NaturalImagePrior& used, bool fitted,
                            const nlohmann::json& fit_details) {
  nlohmann::json r = {{"source", fitted ? "fitted" : (choice.fit ? "fixed: the fit failed" : "fixed")},
                      {"parameter", choice.fit ? nlohmann::json("auto") : nlohmann::json(choice.scale)},
                      {"scale", used.scale},
                      {"alpha", used.alpha}};
  if (choice.fit) r["fit"] = fit_details;
  return r;
}

nlohmann::json prior_decision(const nlohmann::json& prior) {
  const nlohmann::json fit = prior.value("fit", nlohmann::json::object());
  nlohmann::json measured = {{"source", prior.value("source", "")}};
  if (fit.is_object())
    for (const char* key : {"rms_log_residual", "band_cycles_per_px", "rings_used", "band_widened"})
      if (fit.contains(key)) measured[key] = fit[key];
  const std::string criterion =
      prior.value("source", "") == "fitted"
          ? "prior_scale=auto: the scale fitted to the image's power over the band where the largest "
            "blur's OTF stays flat; alpha held (that band is too narrow to pin it)"
          : "prior_scale given, or the fit failed: the scale as given";
  return model_decision("prior", {{"scale", prior.value("scale", 0.0)}, {"alpha", prior.value("alpha", 2.0)}},
                        criterion, measured);
}

}  // namespace psfcam::pipeline::coded
