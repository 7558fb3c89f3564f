#pragma once
// Aperture patterns a client names (capture params, aperture.upload, aperture.evaluate): a
// built-in, a bank id, or a .json / .png file, read only from the allowed roots: the aperture bank
// and the data dir's apertures/ folder (where aperture.optimize writes). Files are opened below a
// root without following any symlink, must be regular files of at most kMaxPatternFileBytes, and a
// PNG's header must declare at most kMaxPatternPixels pixels before it is decoded. Whatever the
// reason a spec cannot be used (missing, outside the roots, a symlink, a FIFO), the error is the
// same not_found.

#include <cstdint>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/budgets.hpp"
#include "psfcam/daemon/errors.hpp"
#include "psfcam/optics/aperture.hpp"

namespace psfcam::daemon {

// The aperture bank: the config's, else /usr/share/psfcam/apertures, else the source tree's.
std::filesystem::path aperture_bank(const config::DaemonConfig& cfg);
// The roots pattern files are read from, in lookup order: the bank, then <data_dir>/apertures.
std::vector<std::filesystem::path> pattern_roots(const config::DaemonConfig& cfg);

// An N x N binary disc of radius radius_frac x N/2 (the daemon's circular and circular-1.5).
cv::Mat disc_pattern(int n, double radius_frac);

// An N x N array of transmittances in [0, 1] (or an object with "pattern" holding one); at most
// kMaxPatternCells rows. CaptureError(invalid_params) naming `field`.
cv::Mat pattern_from_rows(const nlohmann::json& j, const std::string& field);

// The transmittance for a capture or upload: empty for "open", the discs for "circular" and
// "circular-1.5", else a file in the roots (CaptureError: not_found naming `field`, or
// invalid_params / limit_exceeded for a file that is there but unusable). CV_32FC1 in [0, 1], square.
cv::Mat resolve_pattern(const std::string& spec, const config::DaemonConfig& cfg, const std::string& field);

// The pattern for aperture.evaluate: optics' named patterns (circular, circular:R, gaussian,
// gaussian:W, open, levin, veeraraghavan) or a file in the roots, as resolve_pattern reads it.
optics::AperturePattern load_pattern(const std::string& spec, const config::DaemonConfig& cfg,
                                     const std::string& field);

}  // namespace psfcam::daemon
