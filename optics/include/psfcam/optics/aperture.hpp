#pragma once
// Aperture patterns: the transmittance of the lens aperture (or LCoS) on an N×N grid of cells.
// A pattern is CV_32FC1 with values in [0,1], row 0 at the top of the aperture as seen from the
// sensor side. The defocus PSF of a pattern is the pattern scaled to the blur size (docs/methods.md
// §1); see psf.hpp for that scaling.

#include <filesystem>
#include <opencv2/core.hpp>
#include <stdexcept>
#include <string>

namespace psfcam::optics {

// A bad pattern file or name: `field` names the file or field, what() says what was expected.
class ApertureError : public std::runtime_error {
 public:
  ApertureError(std::string field, const std::string& message)
      : std::runtime_error(field + ": " + message), field_(std::move(field)) {}
  const std::string& field() const { return field_; }

 private:
  std::string field_;
};

struct AperturePattern {
  std::string id;           // short name, e.g. "circular", "levin2007", "opt-sigma0.005"
  cv::Mat transmittance;    // CV_32FC1, square, values in [0,1]
  std::string description;  // where it comes from (published / reconstructed / optimised ...)
};

// A disk of radius `radius_fraction` × half the frame, centred in a grid_n × grid_n frame; each
// cell holds the fraction of its area inside the disk (area-correct, so small disks keep their
// true open area).
cv::Mat circular_transmittance(int grid_n, double radius_fraction = 1.0);

// A grey Gaussian aperture centred in a grid_n × grid_n frame: transmittance exp(−r²/2w²) with
// w = `width_fraction` × half the frame, 1 at the centre; each cell holds the mean over its area,
// and the frame truncates the tails (at w = 0.5 the edge midpoints pass e⁻² ≈ 0.14). Used for the
// Gaussian-pair check of ch. 4 (optimal width ratio ≈ 1.7).
cv::Mat gaussian_transmittance(int grid_n, double width_fraction = 0.5);

// The 13×13 binary pattern of Levin et al. 2007 and the 7×7 binary pattern of Veeraraghavan et
// al. 2007. Neither bitmap is in the thesis text, so both are reconstructions made by the method
// each paper describes (see pipeline/README_coded.md "Published patterns"): they are not the published
// bitmaps bit for bit.
cv::Mat levin2007_transmittance();
cv::Mat veeraraghavan2007_transmittance();

// "circular", "circular:0.67" (radius fraction), "gaussian", "gaussian:0.3" (width fraction,
// default 0.5), "levin2007", "veeraraghavan2007", "open" (all cells clear), or a path to a .png /
// .json pattern file. Circular, Gaussian and open patterns are built on circular_grid_n cells.
// Throws ApertureError.
AperturePattern named_aperture(const std::string& spec, int circular_grid_n = 33);

// PNG: 8- or 16-bit grey, one pixel per cell (or an integer upscale of it, see save), 0 = opaque.
// JSON: {"format": "psfcam-aperture/1", "id", "description", "size": N, "pattern": [[...], ...]}
// plus any extra fields (kept by the bank: sigma, criterion, noise model ...).
AperturePattern load_aperture(const std::filesystem::path& path);
void save_aperture_png(const std::filesystem::path& path, const AperturePattern& pattern,
                       int pixels_per_cell = 1);
// `extra_json` is a JSON object text merged into the file (may be empty).
void save_aperture_json(const std::filesystem::path& path, const AperturePattern& pattern,
                        const std::string& extra_json = {});

// Checks a transmittance: CV_32FC1, square, non-empty, finite values in [0,1], some light passes.
void validate_transmittance(const cv::Mat& transmittance, const std::string& field);

// Fraction of the full frame's light the pattern passes (mean transmittance).
double open_fraction(const cv::Mat& transmittance);

// What an LCoS actually shows: reflective cells pass fill_factor·t, and "closed" cells still leak
// 1/contrast of an open one (§3.4.2: fill factor 92 %, contrast 221:1).
cv::Mat lcos_effective_transmittance(const cv::Mat& transmittance, double fill_factor, double contrast);

// Nearest-cell resampling to another grid size (pattern search upsamples 11 → 22 → 33).
cv::Mat resample_transmittance(const cv::Mat& transmittance, int grid_n);

}  // namespace psfcam::optics
