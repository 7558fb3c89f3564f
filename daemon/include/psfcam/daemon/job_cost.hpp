#pragma once
// What pipeline.run, pipeline.refocus and aperture.evaluate will hold in memory, computed from the
// validated params and the session's files' headers before any pixel is read, and checked against
// the config's limits.max_job_bytes (docs/security.md lists the model and the defaults).

#include <cstdint>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <string>

#include "psfcam/daemon/errors.hpp"
#include "psfcam/imageio/imageio.hpp"

namespace psfcam::daemon {

struct JobCost {
  std::uint64_t bytes = 0;
  nlohmann::json counts = nlohmann::json::object();  // what the estimate came from
};

// pipeline.run on a session whose frames.tif has `frames`' shape, with the request's pipeline
// params. Per grey pixel of one page (p pixels, n pages of 16-bit samples):
//   every mode:  the stack as read, 2 bytes per sample, and 64 bytes of per-pixel maps and buffers
//   sweep:       the float stack and its stabilised copy, 8 bytes per pixel per page
//   coded_pair:  the float pair and one 4-byte map per hypothesis kept (max_hypotheses, or the
//                coarse pass over blur_range when it has more)
//   coded_single, diffusion_pair: the float images (each hypothesis is reduced as it is made)
JobCost pipeline_run_cost(const std::string& mode, const imageio::TiffShape& frames,
                          const nlohmann::json& params);

// Reading every page of a float TIFF (pipeline.refocus's index.tif): 4 bytes per sample.
JobCost image_read_cost(const imageio::TiffShape& tiff);

// Refuses with CaptureError(limit_exceeded) naming `field`, data {limit: "max_job_bytes", value:
// limit, bytes, counts}, when the cost is over the limit.
void check_job_bytes(const std::string& method, const JobCost& cost, std::uint64_t limit,
                     const std::string& field);

}  // namespace psfcam::daemon
