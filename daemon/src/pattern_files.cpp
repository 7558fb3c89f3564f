#include "psfcam/daemon/pattern_files.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <opencv2/imgproc.hpp>

#include "psfcam/imageio/confined.hpp"
#include "psfcam/imageio/imageio.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

struct PatternFile {
  std::string bytes;
  fs::path name;  // as found: root / relative path
};

CaptureError no_pattern(const std::string& spec, const std::string& field) {
  return CaptureError(Kind::not_found, field,
                      field + ": no pattern '" + spec +
                          "' among the built-ins, the aperture bank and the data dir's apertures/ folder");
}

bool has_pattern_extension(const fs::path& p) { return p.extension() == ".json" || p.extension() == ".png"; }

// The (root, relative path) pairs a spec may name, in lookup order. An absolute spec counts only
// when it lies (lexically) inside a root; a relative one is a bank id or a path below a root.
std::vector<std::pair<fs::path, std::string>> candidates(const std::string& spec,
                                                         const config::DaemonConfig& cfg) {
  std::vector<std::pair<fs::path, std::string>> out;
  const fs::path s(spec);
  for (const fs::path& root : pattern_roots(cfg)) {
    if (s.is_absolute()) {
      const fs::path rel = s.lexically_normal().lexically_relative(root.lexically_normal());
      if (!rel.empty() && *rel.begin() != ".." && has_pattern_extension(rel))
        out.emplace_back(root, rel.string());
      continue;
    }
    out.emplace_back(root, spec + ".json");
    out.emplace_back(root, spec + ".png");
    if (has_pattern_extension(s)) out.emplace_back(root, spec);
  }
  return out;
}

// The first candidate that opens as a regular file; nullopt when none does (whatever the reason).
std::optional<PatternFile> find_file(const std::string& spec, const config::DaemonConfig& cfg,
                                     const std::string& field) {
  if (spec.empty() || spec.find('\0') != std::string::npos) return std::nullopt;
  for (const auto& [root, rel] : candidates(spec, cfg)) {
    try {
      return PatternFile{imageio::read_file_confined(root, rel, kMaxPatternFileBytes), root / rel};
    } catch (const imageio::NotFound&) {
    } catch (const std::length_error& e) {
      throw CaptureError(Kind::limit_exceeded, field, field + ": pattern file " + rel + ": " + e.what(),
                         {{"limit", "max_pattern_file_bytes"}, {"value", kMaxPatternFileBytes}});
    }
  }
  return std::nullopt;
}

cv::Mat decode_file(const PatternFile& f, const std::string& field, json* parsed) {
  if (f.name.extension() == ".json") {
    json j = json::parse(f.bytes, nullptr, false);
    if (j.is_discarded())
      throw CaptureError(Kind::invalid_params, field,
                         field + ": " + f.name.filename().string() + " is not valid JSON");
    cv::Mat p = pattern_from_rows(j, field);
    if (parsed) *parsed = std::move(j);
    return p;
  }
  cv::Mat img;
  try {
    img = imageio::decode_png_checked(f.bytes, f.name.filename().string(), kMaxPatternPixels);
  } catch (const imageio::ImageIoError& e) {
    const bool too_big = std::string(e.what()).find("allowed") != std::string::npos;
    throw CaptureError(
        too_big ? Kind::limit_exceeded : Kind::invalid_params, field, field + ": " + e.what(),
        too_big ? json{{"limit", "max_pattern_pixels"}, {"value", kMaxPatternPixels}} : json());
  }
  if (img.channels() == 3) cv::cvtColor(img, img, cv::COLOR_BGR2GRAY);
  if (img.channels() == 4) cv::cvtColor(img, img, cv::COLOR_BGRA2GRAY);
  cv::Mat f32;
  img.convertTo(f32, CV_32F,
                img.depth() == CV_16U  ? 1.0 / 65535.0
                : img.depth() == CV_8U ? 1.0 / 255.0
                                       : 1.0);
  if (f32.rows != f32.cols)
    throw CaptureError(Kind::invalid_params, field, field + ": pattern image must be square");
  return f32;
}

bool optics_builtin(const std::string& spec) {
  std::string s = spec;
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  for (const char* name :
       {"circular", "gaussian", "open", "levin", "levin2007", "veeraraghavan", "veeraraghavan2007"})
    if (s == name) return true;
  return s.rfind("circular:", 0) == 0 || s.rfind("gaussian:", 0) == 0;
}

}  // namespace

fs::path aperture_bank(const config::DaemonConfig& cfg) {
  if (!cfg.aperture_bank.empty()) return cfg.aperture_bank;
  std::error_code ec;
  if (fs::is_directory("/usr/share/psfcam/apertures", ec)) return "/usr/share/psfcam/apertures";
  return fs::path(PSFCAM_SOURCE_APERTURE_BANK);
}

std::vector<fs::path> pattern_roots(const config::DaemonConfig& cfg) {
  return {aperture_bank(cfg), cfg.data_dir / "apertures"};
}

cv::Mat disc_pattern(int n, double radius_frac) {
  cv::Mat p(n, n, CV_32F);
  const double c = (n - 1) / 2.0, r = radius_frac * n / 2.0;
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) p.at<float>(y, x) = std::hypot(x - c, y - c) <= r ? 1.f : 0.f;
  return p;
}

cv::Mat pattern_from_rows(const json& j, const std::string& what) {
  const json& rows = j.is_array() ? j : j.is_object() ? j.value("pattern", json()) : json();
  if (!rows.is_array() || rows.empty() || rows.size() > static_cast<std::size_t>(kMaxPatternCells))
    throw CaptureError(
        Kind::invalid_params, what,
        what + ": expected an N x N array of transmittances, N at most " + std::to_string(kMaxPatternCells));
  const int n = static_cast<int>(rows.size());
  cv::Mat p(n, n, CV_32F);
  for (int y = 0; y < n; ++y) {
    const json& row = rows[static_cast<std::size_t>(y)];
    if (!row.is_array() || row.size() != rows.size())
      throw CaptureError(Kind::invalid_params, what,
                         what + ": row " + std::to_string(y) + " is not of length " + std::to_string(n));
    for (int x = 0; x < n; ++x) {
      const auto& v = row[static_cast<std::size_t>(x)];
      if (!v.is_number() || !(v.get<double>() >= 0) || v.get<double>() > 1)
        throw CaptureError(Kind::invalid_params, what, what + ": values must be numbers in [0, 1]");
      p.at<float>(y, x) = v.get<float>();
    }
  }
  return p;
}

cv::Mat resolve_pattern(const std::string& spec, const config::DaemonConfig& cfg, const std::string& field) {
  if (spec == "open") return {};
  if (spec == "circular") return disc_pattern(33, 1.0);
  if (spec == "circular-1.5") return disc_pattern(33, 1.0 / 1.5);
  const auto file = find_file(spec, cfg, field);
  if (!file) throw no_pattern(spec, field);
  return decode_file(*file, field, nullptr);
}

optics::AperturePattern load_pattern(const std::string& spec, const config::DaemonConfig& cfg,
                                     const std::string& field) {
  const auto file = find_file(spec, cfg, field);
  if (!file) {
    if (!optics_builtin(spec)) throw no_pattern(spec, field);
    try {
      return optics::named_aperture(spec);
    } catch (const optics::ApertureError& e) {
      throw CaptureError(Kind::invalid_params, field, field + ": " + e.what());
    }
  }
  json parsed;
  optics::AperturePattern p;
  p.transmittance = decode_file(*file, field, &parsed);
  p.id = parsed.is_object() ? parsed.value("id", file->name.stem().string()) : file->name.stem().string();
  p.description = parsed.is_object() ? parsed.value("description", std::string())
                                     : "loaded from " + file->name.filename().string();
  try {
    optics::validate_transmittance(p.transmittance, field);
  } catch (const optics::ApertureError& e) {
    throw CaptureError(Kind::invalid_params, field, e.what());
  }
  return p;
}

}  // namespace psfcam::daemon
