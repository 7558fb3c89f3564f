#include "psfcam/daemon/job_cost.hpp"

#include <algorithm>
#include <cmath>

#include "psfcam/pipeline/coded/pair_dfd.hpp"
#include "psfcam/pipeline/coded/session_io.hpp"
#include "psfcam/pipeline/presets.hpp"
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::daemon {
using nlohmann::json;

namespace {

// Per-pixel maps and work buffers every mode holds beside its images (outputs, pyramids, spectra).
constexpr double kMapBytesPerPixel = 64;

double number_or(const json& p, const char* key, double fallback) {
  return p.contains(key) && p[key].is_number() ? p[key].get<double>() : fallback;
}

// The hypotheses pair_dfd keeps a map of: max_hypotheses, or the coarse pass when it has more.
// coarse_step_px "auto" (not a number) counts as the 1 px default: the auto spacing widens its steps
// to fit max_hypotheses unless they are all 2 px already, so its coarse pass is never longer.
double pair_hypotheses(const json& p) {
  const pipeline::coded::PairDfdSettings d;
  const double max_h = std::clamp(number_or(p, "max_hypotheses", d.max_hypotheses), 1.0, 500.0);
  if (!p.contains("blur_range")) return max_h;
  try {
    const auto [lo, hi] = pipeline::coded::parse_range(p["blur_range"], "params.blur_range");
    const double step = std::max(number_or(p, "coarse_step_px", d.coarse_step), 0.05);
    const double coarse = std::floor(std::abs(hi - lo) / step) + 1;
    return std::max(max_h, std::isfinite(coarse) ? coarse : 1e18);
  } catch (const pipeline::PipelineError&) {
    return max_h;  // the run itself names the bad range
  }
}

}  // namespace

JobCost pipeline_run_cost(const std::string& mode, const imageio::TiffShape& frames, const json& params) {
  const double pages = static_cast<double>(frames.pages);
  const double samples = static_cast<double>(frames.max_page_samples);
  const double pixels = samples / std::max(1, frames.channels);
  double per_pixel = kMapBytesPerPixel;
  JobCost c;
  c.counts = {{"width", frames.width}, {"height", frames.height}, {"pages", frames.pages}};
  if (mode == "sweep") {
    per_pixel += 8 * pages;
  } else if (mode == "coded_pair") {
    // The preset's hypothesis settings count where the request does not set its own.
    json resolved = params;
    try {
      resolved = pipeline::apply_preset(mode, params);
    } catch (const pipeline::PipelineError&) {
      // the run itself names the bad preset
    }
    const double h = pair_hypotheses(resolved);
    per_pixel += 8 + 4 * h;
    c.counts["hypotheses"] = h;
  } else {
    per_pixel += 4 * pages;
  }
  const double bytes = 2 * samples * pages + pixels * per_pixel;
  c.bytes = bytes >= 1.8e19 ? UINT64_MAX : static_cast<std::uint64_t>(bytes);
  return c;
}

JobCost image_read_cost(const imageio::TiffShape& tiff) {
  JobCost c;
  c.bytes = 4 * tiff.max_page_samples * tiff.pages;
  c.counts = {{"width", tiff.width}, {"height", tiff.height}, {"pages", tiff.pages}};
  return c;
}

void check_job_bytes(const std::string& method, const JobCost& cost, std::uint64_t limit,
                     const std::string& field) {
  if (cost.bytes <= limit) return;
  auto mib = [](std::uint64_t b) { return std::to_string(b >> 20) + " MiB"; };
  throw CaptureError(
      CaptureError::Kind::limit_exceeded, field,
      "max_job_bytes: " + method + " would hold about " + mib(cost.bytes) + " (" + cost.counts.dump() +
          "), the limit is " + mib(limit),
      {{"limit", "max_job_bytes"}, {"value", limit}, {"bytes", cost.bytes}, {"counts", cost.counts}});
}

}  // namespace psfcam::daemon
