#include "psfcam/optics/aperture.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "psfcam/imageio/imageio.hpp"

namespace psfcam::optics {
namespace {

// An imageio error's reason, without the file name it starts with (ApertureError names the file).
std::string reason(const imageio::ImageIoError& e) {
  const std::string what = e.what(), prefix = e.path().string() + ": ";
  return what.rfind(prefix, 0) == 0 ? what.substr(prefix.size()) : what;
}

cv::Mat from_bits(const char* const* rows, int n) {
  cv::Mat t(n, n, CV_32FC1);
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) t.at<float>(y, x) = rows[y][x] == '1' ? 1.0f : 0.0f;
  return t;
}

std::string lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  return s;
}

}  // namespace

cv::Mat circular_transmittance(int grid_n, double radius_fraction) {
  if (grid_n < 1) throw ApertureError("grid_n", "expected a grid size >= 1");
  if (!(radius_fraction > 0.0) || radius_fraction > 1.0)
    throw ApertureError("radius_fraction", "expected a radius fraction in (0, 1]");
  // Supersample each cell 16×16: enough that the open area is within 0.5 % of π r² for N >= 7.
  constexpr int kSub = 16;
  const double radius = radius_fraction * grid_n / 2.0;
  const double centre = grid_n / 2.0;
  cv::Mat t(grid_n, grid_n, CV_32FC1);
  for (int y = 0; y < grid_n; ++y) {
    for (int x = 0; x < grid_n; ++x) {
      int inside = 0;
      for (int sy = 0; sy < kSub; ++sy) {
        const double py = y + (sy + 0.5) / kSub - centre;
        for (int sx = 0; sx < kSub; ++sx) {
          const double px = x + (sx + 0.5) / kSub - centre;
          inside += (px * px + py * py <= radius * radius) ? 1 : 0;
        }
      }
      t.at<float>(y, x) = static_cast<float>(inside) / (kSub * kSub);
    }
  }
  return t;
}

cv::Mat gaussian_transmittance(int grid_n, double width_fraction) {
  if (grid_n < 1) throw ApertureError("grid_n", "expected a grid size >= 1");
  if (!(width_fraction > 0.0) || width_fraction > 1.0)
    throw ApertureError("width_fraction", "expected a width fraction in (0, 1]");
  // The same 16×16 supersampling as the disk: each cell is the mean transmittance over its area,
  // so narrow Gaussians (a few cells wide) keep their true light.
  constexpr int kSub = 16;
  const double w = width_fraction * grid_n / 2.0;
  const double centre = grid_n / 2.0;
  const double inv_2w2 = 1.0 / (2.0 * w * w);
  cv::Mat t(grid_n, grid_n, CV_32FC1);
  for (int y = 0; y < grid_n; ++y) {
    for (int x = 0; x < grid_n; ++x) {
      double sum = 0.0;
      for (int sy = 0; sy < kSub; ++sy) {
        const double py = y + (sy + 0.5) / kSub - centre;
        for (int sx = 0; sx < kSub; ++sx) {
          const double px = x + (sx + 0.5) / kSub - centre;
          sum += std::exp(-(px * px + py * py) * inv_2w2);
        }
      }
      t.at<float>(y, x) = static_cast<float>(sum / (kSub * kSub));
    }
  }
  return t;
}

// Reconstruction of Levin et al. 2007: a 13×13 binary pattern chosen (by greedy bit flips from a
// fixed random start) to maximise the smallest symmetrised KL divergence between the image
// spectra it produces at blur scales 1, 2 and 3 under the 1/f² prior — the depth-discrimination
// idea of that paper. Open fraction 0.53.
cv::Mat levin2007_transmittance() {
  static const char* const kRows[13] = {"1100000001110", "0010100100001", "1111110110011", "0011111111111",
                                        "0101111000000", "0101110010110", "1000110110000", "0101111100000",
                                        "0100101111110", "0011111000010", "1000110111110", "1111111001110",
                                        "0000110101001"};
  return from_bits(kRows, 13);
}

// Reconstruction of Veeraraghavan et al. 2007: start from the 7×7 MURA and flip bits while the
// smallest magnitude of the zero-padded DFT grows (that paper's criterion: maximise the minimum
// of the power spectrum), then keep the binary result. Open fraction 0.59.
cv::Mat veeraraghavan2007_transmittance() {
  static const char* const kRows[7] = {"1010101", "1110100", "1110100", "1001111",
                                       "1110100", "1001011", "1001011"};
  return from_bits(kRows, 7);
}

void validate_transmittance(const cv::Mat& t, const std::string& field) {
  if (t.empty()) throw ApertureError(field, "the pattern is empty");
  if (t.type() != CV_32FC1) throw ApertureError(field, "expected a single-channel float pattern");
  if (t.rows != t.cols)
    throw ApertureError(
        field, "expected a square pattern, got " + std::to_string(t.rows) + "x" + std::to_string(t.cols));
  double lo = 0, hi = 0;
  cv::minMaxLoc(t, &lo, &hi);
  if (!std::isfinite(lo) || !std::isfinite(hi) || cv::checkRange(t) == false)
    throw ApertureError(field, "the pattern holds non-finite values");
  if (lo < 0.0 || hi > 1.0) throw ApertureError(field, "expected transmittance values in [0, 1]");
  if (cv::sum(t)[0] <= 0.0) throw ApertureError(field, "the pattern passes no light");
}

double open_fraction(const cv::Mat& t) { return cv::mean(t)[0]; }

cv::Mat lcos_effective_transmittance(const cv::Mat& t, double fill_factor, double contrast) {
  if (!(fill_factor > 0.0 && fill_factor <= 1.0))
    throw ApertureError("fill_factor", "expected a fill factor in (0, 1]");
  if (!(contrast >= 1.0)) throw ApertureError("contrast", "expected a contrast ratio >= 1");
  const double leak = 1.0 / contrast;
  cv::Mat out;
  t.convertTo(out, CV_32FC1, fill_factor * (1.0 - leak), fill_factor * leak);
  return out;
}

cv::Mat resample_transmittance(const cv::Mat& t, int grid_n) {
  cv::Mat out;
  cv::resize(t, out, cv::Size(grid_n, grid_n), 0, 0, cv::INTER_NEAREST);
  return out;
}

namespace {

// The number after "name:" in a spec such as "circular:0.67", or `fallback` when there is none.
double spec_parameter(const std::string& spec, std::size_t name_length, double fallback,
                      const std::string& expected) {
  if (spec.size() <= name_length + 1) return fallback;
  try {
    std::size_t used = 0;
    const double v = std::stod(spec.substr(name_length + 1), &used);
    if (used != spec.size() - name_length - 1) throw std::invalid_argument("trailing characters");
    return v;
  } catch (const std::exception&) {
    throw ApertureError(spec, "expected " + expected);
  }
}

}  // namespace

AperturePattern named_aperture(const std::string& spec, int circular_grid_n) {
  const std::string s = lower(spec);
  if (s == "circular" || s.rfind("circular:", 0) == 0) {
    const double r = spec_parameter(s, 8, 1.0, "circular:<radius fraction in (0,1]>");
    std::ostringstream d;
    d << "circular aperture, radius " << r << " of the frame";
    return {r == 1.0 ? "circular" : spec, circular_transmittance(circular_grid_n, r), d.str()};
  }
  if (s == "gaussian" || s.rfind("gaussian:", 0) == 0) {
    const double w = spec_parameter(s, 8, 0.5, "gaussian:<width fraction in (0,1]>");
    std::ostringstream d;
    d << "Gaussian aperture exp(-r^2/2w^2), w = " << w << " of the half frame";
    try {
      return {s == "gaussian" ? "gaussian" : spec, gaussian_transmittance(circular_grid_n, w), d.str()};
    } catch (const ApertureError& e) {
      throw ApertureError(spec, e.what());
    }
  }
  if (s == "open")
    return {"open", cv::Mat(circular_grid_n, circular_grid_n, CV_32FC1, cv::Scalar(1.0f)),
            "fully open square frame"};
  if (s == "levin2007" || s == "levin")
    return {"levin2007", levin2007_transmittance(),
            "Levin et al. 2007 13x13 binary pattern (reconstruction, see README_coded.md)"};
  if (s == "veeraraghavan2007" || s == "veeraraghavan")
    return {"veeraraghavan2007", veeraraghavan2007_transmittance(),
            "Veeraraghavan et al. 2007 7x7 binary pattern (reconstruction, see README_coded.md)"};
  const std::filesystem::path path(spec);
  if (std::filesystem::exists(path)) return load_aperture(path);
  throw ApertureError(spec,
                      "not a pattern name (circular, circular:R, gaussian, gaussian:W, open, "
                      "levin2007, veeraraghavan2007) nor an existing .png/.json file");
}

AperturePattern load_aperture(const std::filesystem::path& path) {
  const std::string ext = lower(path.extension().string());
  AperturePattern p;
  p.id = path.stem().string();
  if (ext == ".json") {
    std::ifstream in(path);
    if (!in) throw ApertureError(path.string(), "cannot open the pattern file");
    nlohmann::json j;
    try {
      in >> j;
    } catch (const nlohmann::json::exception& e) {
      throw ApertureError(path.string(), std::string("not valid JSON: ") + e.what());
    }
    if (!j.contains("pattern") || !j["pattern"].is_array() || j["pattern"].empty())
      throw ApertureError(path.string() + ": pattern", "expected a non-empty array of rows");
    const auto& rows = j["pattern"];
    const int n = static_cast<int>(rows.size());
    p.transmittance = cv::Mat(n, n, CV_32FC1);
    for (int y = 0; y < n; ++y) {
      if (!rows[y].is_array() || static_cast<int>(rows[y].size()) != n)
        throw ApertureError(path.string() + ": pattern[" + std::to_string(y) + "]",
                            "expected " + std::to_string(n) + " numbers (a square pattern)");
      for (int x = 0; x < n; ++x) {
        if (!rows[y][x].is_number())
          throw ApertureError(path.string() + ": pattern", "expected numbers in [0, 1]");
        p.transmittance.at<float>(y, x) = rows[y][x].get<float>();
      }
    }
    p.id = j.value("id", p.id);
    p.description = j.value("description", std::string());
  } else {
    cv::Mat raw;
    try {
      raw = imageio::read_image(path);
    } catch (const imageio::ImageIoError& e) {
      throw ApertureError(path.string(), "cannot read the pattern image: " + reason(e));
    }
    if (raw.channels() == 3) cv::cvtColor(raw, raw, cv::COLOR_BGR2GRAY);
    const double scale = raw.depth() == CV_16U ? 1.0 / 65535.0 : raw.depth() == CV_8U ? 1.0 / 255.0 : 1.0;
    raw.convertTo(p.transmittance, CV_32FC1, scale);
    p.description = "loaded from " + path.filename().string();
  }
  validate_transmittance(p.transmittance, path.string());
  return p;
}

void save_aperture_png(const std::filesystem::path& path, const AperturePattern& pattern,
                       int pixels_per_cell) {
  validate_transmittance(pattern.transmittance, pattern.id);
  if (pixels_per_cell < 1) throw ApertureError("pixels_per_cell", "expected >= 1");
  cv::Mat img16;
  pattern.transmittance.convertTo(img16, CV_16UC1, 65535.0);
  if (pixels_per_cell > 1)
    cv::resize(img16, img16, cv::Size(), pixels_per_cell, pixels_per_cell, cv::INTER_NEAREST);
  try {
    imageio::write_png(path, img16);
  } catch (const imageio::ImageIoError& e) {
    throw ApertureError(path.string(), "cannot write PNG: " + reason(e));
  }
}

void save_aperture_json(const std::filesystem::path& path, const AperturePattern& pattern,
                        const std::string& extra_json) {
  validate_transmittance(pattern.transmittance, pattern.id);
  nlohmann::json j = nlohmann::json::object();
  if (!extra_json.empty()) j = nlohmann::json::parse(extra_json);
  j["format"] = "psfcam-aperture/1";
  j["id"] = pattern.id;
  j["description"] = pattern.description;
  const int n = pattern.transmittance.rows;
  j["size"] = n;
  j["open_fraction"] = open_fraction(pattern.transmittance);
  nlohmann::json rows = nlohmann::json::array();
  for (int y = 0; y < n; ++y) {
    nlohmann::json row = nlohmann::json::array();
    for (int x = 0; x < n; ++x) {
      // Four decimals: continuous patterns stay exact to 1e-4, binary ones print as 0/1.
      const double v = std::round(pattern.transmittance.at<float>(y, x) * 1e4) / 1e4;
      if (v == 0.0 || v == 1.0)
        row.push_back(static_cast<int>(v));
      else
        row.push_back(v);
    }
    rows.push_back(row);
  }
  j["pattern"] = rows;
  const std::filesystem::path tmp = path.string() + ".tmp";
  {
    std::ofstream out(tmp);
    if (!out) throw ApertureError(path.string(), "cannot write the pattern file");
    out << j.dump(1) << "\n";
  }
  std::filesystem::rename(tmp, path);
}

}  // namespace psfcam::optics
