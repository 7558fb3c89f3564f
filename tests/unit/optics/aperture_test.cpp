#include "psfcam/optics/aperture.hpp"
#include "psfcam/optics/psf.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>

using namespace psfcam::optics;

namespace {
std::filesystem::path temp_dir(const std::string& name) {
  auto d = std::filesystem::temp_directory_path() / ("psfcam_aperture_" + name);
  std::filesystem::remove_all(d);
  std::filesystem::create_directories(d);
  return d;
}
bool is_binary(const cv::Mat& t) {
  for (int y = 0; y < t.rows; ++y)
    for (int x = 0; x < t.cols; ++x)
      if (t.at<float>(y, x) != 0.0f && t.at<float>(y, x) != 1.0f) return false;
  return true;
}
}  // namespace

TEST(CircularAperture, OpenAreaMatchesTheDisk) {
  // 16× supersampling per cell: the disk area is exact to well under 0.5 %.
  for (double r : {1.0, 0.67, 0.4}) {
    const cv::Mat t = circular_transmittance(33, r);
    EXPECT_NEAR(open_fraction(t), M_PI / 4.0 * r * r, 0.005 * M_PI / 4.0 * r * r) << "radius " << r;
  }
}

TEST(CircularAperture, RejectsBadRadius) {
  EXPECT_THROW(circular_transmittance(13, 0.0), ApertureError);
  EXPECT_THROW(circular_transmittance(13, 1.5), ApertureError);
}

TEST(PublishedPatterns, HaveThePublishedGridsAndAreBinary) {
  const cv::Mat levin = levin2007_transmittance(), veer = veeraraghavan2007_transmittance();
  EXPECT_EQ(levin.rows, 13);
  EXPECT_EQ(veer.rows, 7);
  EXPECT_TRUE(is_binary(levin));
  EXPECT_TRUE(is_binary(veer));
  EXPECT_NO_THROW(validate_transmittance(levin, "levin"));
}

TEST(NamedAperture, ResolvesNamesAndRejectsUnknownOnes) {
  EXPECT_EQ(named_aperture("levin2007").id, "levin2007");
  EXPECT_EQ(named_aperture("circular:0.5").transmittance.rows, 33);
  try {
    named_aperture("no-such-pattern");
    FAIL() << "expected ApertureError";
  } catch (const ApertureError& e) {
    EXPECT_EQ(e.field(), "no-such-pattern");
  }
}

TEST(ApertureFiles, JsonRoundTripKeepsValuesAndExtraFields) {
  const auto dir = temp_dir("json");
  AperturePattern p{"test", circular_transmittance(9, 0.8), "a test disk"};
  save_aperture_json(dir / "p.json", p, R"({"sigma": 0.005})");
  const AperturePattern q = load_aperture(dir / "p.json");
  EXPECT_EQ(q.id, "test");
  // four decimals are written: values agree to 5e-5
  EXPECT_LE(cv::norm(p.transmittance, q.transmittance, cv::NORM_INF), 5e-5);
  std::ifstream in(dir / "p.json");
  std::string text((std::istreambuf_iterator<char>(in)), {});
  EXPECT_NE(text.find("\"sigma\""), std::string::npos);
}

TEST(ApertureFiles, PngRoundTripWithUpscaledCells) {
  const auto dir = temp_dir("png");
  AperturePattern p{"levin", levin2007_transmittance(), ""};
  save_aperture_png(dir / "p.png", p, 1);
  EXPECT_EQ(cv::norm(load_aperture(dir / "p.png").transmittance, p.transmittance, cv::NORM_INF), 0.0);
}

TEST(ApertureFiles, BadJsonNamesTheFileAndField) {
  const auto dir = temp_dir("bad");
  std::ofstream(dir / "bad.json") << R"({"pattern": [[1, 0], [1]]})";
  try {
    load_aperture(dir / "bad.json");
    FAIL() << "expected ApertureError";
  } catch (const ApertureError& e) {
    EXPECT_NE(std::string(e.what()).find("pattern[1]"), std::string::npos);
  }
  std::ofstream(dir / "dark.json") << R"({"pattern": [[0, 0], [0, 0]]})";
  EXPECT_THROW(load_aperture(dir / "dark.json"), ApertureError);
}

TEST(LcosTransmittance, ClosedCellsLeakByTheContrastAndOpenOnesLoseTheFill) {
  const cv::Mat t = levin2007_transmittance();
  const cv::Mat e = lcos_effective_transmittance(t, 0.92, 221.0);
  double lo = 0, hi = 0;
  cv::minMaxLoc(e, &lo, &hi);
  EXPECT_NEAR(lo, 0.92 / 221.0, 1e-6);
  EXPECT_NEAR(hi, 0.92, 1e-6);
}

TEST(ApertureResample, NearestCellUpsamplingKeepsTheOpenFraction) {
  const cv::Mat t = levin2007_transmittance();
  EXPECT_NEAR(open_fraction(resample_transmittance(t, 26)), open_fraction(t), 1e-9);
}
