#include "psfcam/optics/aperture.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "psfcam/optics/psf.hpp"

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

TEST(GaussianAperture, LightAndCentreMatchTheGaussian) {
  // Untruncated, the mean transmittance of exp(−r²/2w²) over an N×N frame is 2πw²/N² with
  // w = f·N/2, i.e. π f²/2. At f = 0.2 the frame edge lies 5 w from the centre, so truncation
  // removes under 1e-5 of the light, and 16× supersampling of a 3.3-cell-wide Gaussian is exact to
  // well under 0.1 %. The centre cell of an odd grid is the mean over ±½ cell around the peak,
  // ≈ 1 − 1/(12 w²) = 0.992 for w = 3.3 cells: within 1 % of 1.
  const cv::Mat t = gaussian_transmittance(33, 0.2);
  EXPECT_NEAR(open_fraction(t), M_PI * 0.2 * 0.2 / 2.0, 1e-3 * M_PI * 0.2 * 0.2 / 2.0);
  EXPECT_NEAR(t.at<float>(16, 16), 1.0, 0.01);
  // One width out from the centre (w = 3.3 cells: cell 16 + 3.3 → between cells 19 and 20) the
  // transmittance falls through e^-1/2 = 0.607.
  EXPECT_GT(t.at<float>(16, 19), 0.607f);
  EXPECT_LT(t.at<float>(16, 20), 0.607f);
  // Grey and symmetric under 90° rotation (the pair criterion's front/behind ambiguity).
  cv::Mat rotated;
  cv::rotate(t, rotated, cv::ROTATE_90_CLOCKWISE);
  EXPECT_LT(cv::norm(t, rotated, cv::NORM_INF), 1e-6);
  EXPECT_THROW(gaussian_transmittance(33, 0.0), ApertureError);
  EXPECT_THROW(gaussian_transmittance(33, 1.5), ApertureError);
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
  // "gaussian" is w = 0.5 of the half frame; "gaussian:W" any width in (0, 1].
  EXPECT_EQ(cv::norm(named_aperture("gaussian").transmittance, gaussian_transmittance(33, 0.5), cv::NORM_INF),
            0.0);
  EXPECT_EQ(named_aperture("gaussian:0.3").id, "gaussian:0.3");
  EXPECT_THROW(named_aperture("gaussian:wide"), ApertureError);
  EXPECT_THROW(named_aperture("gaussian:2"), ApertureError);
  EXPECT_THROW(named_aperture("circular:0.5x"), ApertureError);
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
