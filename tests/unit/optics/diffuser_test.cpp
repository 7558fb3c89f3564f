#include "psfcam/optics/diffuser.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <numbers>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

namespace psfcam::optics {
namespace {

constexpr double kDeg = std::numbers::pi / 180.0;

// Second moment Σ k·x² of a kernel about its centre along x (CV_32FC1, odd size).
double second_moment_x(const cv::Mat& k) {
  const int half = k.cols / 2;
  double m = 0.0;
  for (int y = 0; y < k.rows; ++y)
    for (int x = 0; x < k.cols; ++x) m += k.at<float>(y, x) * (x - half) * (x - half);
  return m;
}

TEST(DiffuserSpec, ParsesStdFwhmAndPillboxForms) {
  const Diffuser g = parse_diffuser("gaussian:20deg");
  EXPECT_EQ(g.profile, DiffuserProfile::kGaussian);
  EXPECT_NEAR(g.angle_rad, 20.0 * kDeg, 1e-12);
  const Diffuser f = parse_diffuser("gaussian:fwhm=47deg");
  EXPECT_NEAR(f.angle_rad, 47.0 * kDeg / kGaussianFwhmPerStd, 1e-12);
  EXPECT_NEAR(parse_diffuser("Gaussian:std=5deg").angle_rad, 5.0 * kDeg, 1e-12);
  const Diffuser p = parse_diffuser("pillbox:5");
  EXPECT_EQ(p.profile, DiffuserProfile::kPillbox);
  EXPECT_NEAR(p.angle_rad, 5.0 * kDeg, 1e-12);
  EXPECT_NEAR(parse_diffuser("pillbox:0.1rad").angle_rad, 0.1, 1e-12);
  EXPECT_EQ(parse_diffuser(to_string(g)).angle_rad, g.angle_rad);
}

TEST(DiffuserSpec, RejectsBadSpecsNamingTheField) {
  for (const char* bad : {"gaussian", "cloud:5deg", "gaussian:abc", "gaussian:0deg", "gaussian:95deg",
                          "pillbox:fwhm=5deg", "gaussian:width=5deg", "gaussian:5degx"}) {
    try {
      parse_diffuser(bad, "--diffuser");
      ADD_FAILURE() << bad << " was accepted";
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find("--diffuser"), std::string::npos) << e.what();
    }
  }
}

TEST(DiffuserGeometry, SizeAndDepthInvertEachOtherOnAndOffAxis) {
  const double theta = 20.0 * kDeg;
  for (double alpha : {0.0, 10.0 * kDeg, 25.0 * kDeg}) {
    for (double z : {0.05, 0.29, 1.45, 40.0, 800.0}) {
      const double r = diffusion_radius_sensor_mm(theta, 500.0, z, 55.6, alpha);
      EXPECT_NEAR(depth_from_diffusion_radius_mm(theta, 500.0, r, 55.6, alpha), z, 1e-9 * (1.0 + z));
    }
  }
  // eq 5.3 is eq 5.2 projected to the sensor by V/U: r = (V/U)·AB/2
  const double ab = diffusion_size_on_diffuser_mm(theta, 500.0, 3.0, 10.0 * kDeg);
  EXPECT_NEAR(diffusion_radius_sensor_mm(theta, 500.0, 3.0, 55.6, 10.0 * kDeg), 55.6 / 500.0 * ab / 2.0,
              1e-12);
  // beyond the asymptote r → V·tanθ/cos²α no depth exists
  EXPECT_TRUE(std::isnan(depth_from_diffusion_radius_mm(theta, 500.0, 55.6 * std::tan(theta), 55.6, 0.0)));
  EXPECT_TRUE(std::isnan(depth_from_diffusion_radius_mm(theta, 500.0, -0.1, 55.6, 0.0)));
  EXPECT_EQ(diffusion_radius_sensor_mm(theta, 500.0, 0.0, 55.6, 0.0), 0.0);
}

TEST(DiffuserGeometry, FieldAngleComesFromPixelPositionPitchAndV) {
  DiffuserCamera cam{500.0, 50.0, 0.01, 100.0, 50.0};
  EXPECT_NEAR(field_angle_rad(cam, 100.0, 50.0), 0.0, 1e-15);
  // 300 px right of the axis at 10 µm = 3 mm on the sensor, V = 50 mm
  EXPECT_NEAR(field_angle_rad(cam, 400.0, 50.0), std::atan(3.0 / 50.0), 1e-12);
  const cv::Mat c2 = field_angle_cos2_map(cam, cv::Size(500, 200));
  const double a = field_angle_rad(cam, 400.0, 150.0);
  EXPECT_NEAR(c2.at<float>(150, 400), std::cos(a) * std::cos(a), 1e-6);
  // the per-pixel depth map uses that angle
  cv::Mat sizes(200, 500, CV_32FC1, cv::Scalar(4.0f));
  const Diffuser d{DiffuserProfile::kGaussian, 20.0 * kDeg};
  const cv::Mat z = depth_map_from_diffusion_sizes(d, cam, sizes);
  EXPECT_NEAR(z.at<float>(150, 400), depth_from_diffusion_size_mm(d, cam, 4.0, a), 1e-4);
  EXPECT_LT(z.at<float>(150, 400), z.at<float>(50, 100));  // off-axis points diffuse more per mm
}

TEST(DiffuserGeometry, VirtualApertureOfFiveDegreesAtOneMetreIs175mm) {
  // §5.4.1: a 5° pillbox 1 m away acts as a 17.5 cm aperture
  EXPECT_NEAR(virtual_aperture_mm(5.0 * kDeg, 1000.0), 175.0, 0.5);
  EXPECT_GT(virtual_aperture_mm(5.0 * kDeg, 1000.0, 10.0 * kDeg), virtual_aperture_mm(5.0 * kDeg, 1000.0));
}

TEST(DiffuserGeometry, SensitivityIsTheDerivativeOfKernelDiameterNearTheDiffuser) {
  // S = m·2·tanθ (§5.4.2) is d(2r)/dZ at Z → 0, where m = V/U
  const double theta = 5.0 * kDeg;
  const double u = 300.0;
  const double v = 31.86;
  const double dz = 1e-4;
  const double slope = 2.0 * diffusion_radius_sensor_mm(theta, u, dz, v) / dz;
  EXPECT_NEAR(dfdiff_depth_sensitivity(theta, v / u), slope, 1e-6 * slope + 1e-9);
  // DFD with the virtual aperture as its lens has the same sensitivity (the DFD ↔ DFDiff analogy)
  EXPECT_NEAR(dfd_depth_sensitivity(virtual_aperture_mm(theta, u), v / u, u), slope, 1e-6);
}

// Table 5.1 (FOV 225 × 150 mm; Canon EOS 20D 22.5 × 15 mm, 8 µm pixels). The table's numbers did not
// survive text extraction; the text states its first row (500 mm, 10 px/mm → EFL 50 mm, D = 400 mm)
// and that 5000 mm at 10 px/mm needs a 500 mm lens with a 4 m aperture. The other cells follow from
// S = m·D/U and S = m·2·tanθ, which these rows pin down.
TEST(DfdiffDesign, ReproducesThesisTable51) {
  struct Row {
    double distance_mm, precision, efl_mm, aperture_mm, f_number, theta_deg;
  };
  // clang-format off
  const Row rows[] = {
      {500, 10, 50, 400, 0.125, 21.801}, {500, 1, 50, 40, 1.25, 2.291},   {500, 0.1, 50, 4, 12.5, 0.2292},
      {1000, 10, 100, 800, 0.125, 21.801}, {1000, 1, 100, 80, 1.25, 2.291}, {1000, 0.1, 100, 8, 12.5, 0.2292},
      {5000, 10, 500, 4000, 0.125, 21.801}, {5000, 1, 500, 400, 1.25, 2.291}, {5000, 0.1, 500, 40, 12.5, 0.2292},
  };
  // clang-format on
  for (const Row& row : rows) {
    DfdiffDesignRequest req;
    req.fov_width_mm = 225.0;
    req.fov_height_mm = 150.0;
    req.object_distance_mm = row.distance_mm;
    req.precision_px_per_mm = row.precision;
    const DfdiffDesign d = design_dfdiff(req);
    EXPECT_NEAR(d.magnification, 0.1, 1e-12);
    EXPECT_NEAR(d.efl_mm, row.efl_mm, 1e-9);
    EXPECT_NEAR(d.dfd_aperture_mm, row.aperture_mm, 1e-6 * row.aperture_mm);
    EXPECT_NEAR(d.dfd_f_number, row.f_number, 1e-9);
    EXPECT_NEAR(d.dfdiff_angle_rad / kDeg, row.theta_deg, 1e-3);
    // the diffuser's virtual aperture matches the DFD aperture (same sensitivity)
    EXPECT_NEAR(d.dfdiff_virtual_f_number, row.f_number, 1e-9);
  }
  DfdiffDesignRequest bad;
  EXPECT_THROW(design_dfdiff(bad), std::invalid_argument);
}

TEST(DiffusionKernels, HaveUnitEnergyAtAnySize) {
  for (double s : {0.0, 0.2, 0.5, 1.0, 2.7, 9.3}) {
    EXPECT_NEAR(cv::sum(pillbox_kernel(s))[0], 1.0, 1e-5) << s;
    EXPECT_NEAR(cv::sum(gaussian_kernel(s))[0], 1.0, 1e-5) << s;
  }
  const cv::Mat delta = gaussian_kernel(0.0);
  EXPECT_FLOAT_EQ(delta.at<float>(delta.rows / 2, delta.cols / 2), 1.0f);
  EXPECT_THROW(pillbox_kernel(-1.0), std::invalid_argument);
  EXPECT_THROW(gaussian_kernel(std::nan("")), std::invalid_argument);
}

TEST(DiffusionKernels, PillboxPixelsHoldExactDiskOverlapAreas) {
  const double r = 3.3;
  const cv::Mat k = pillbox_kernel(r);
  const int c = k.cols / 2;
  const double area = std::numbers::pi * r * r;
  // a pixel fully inside holds 1/area; one fully outside 0
  EXPECT_NEAR(k.at<float>(c, c), 1.0 / area, 1e-6);
  EXPECT_NEAR(k.at<float>(c, c + 2), 1.0 / area, 1e-6);
  EXPECT_EQ(k.at<float>(c + 3, c + 3), 0.0f);  // corner (2.5, 2.5) is 3.54 from the centre
  // brute-force overlap of the boundary pixel (3, 0): [2.5, 3.5] × [−0.5, 0.5]
  int inside = 0;
  const int n = 2000;
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j) {
      const double x = 2.5 + (i + 0.5) / n;
      const double y = -0.5 + (j + 0.5) / n;
      inside += (x * x + y * y <= r * r);
    }
  EXPECT_NEAR(k.at<float>(c, c + 3) * area, static_cast<double>(inside) / (n * n), 1e-4);
  // second moment of a uniform disk is r²/4 per axis (+1/12 from pixel integration)
  EXPECT_NEAR(second_moment_x(pillbox_kernel(8.0)), 64.0 / 4.0 + 1.0 / 12.0, 0.02);
}

TEST(DiffusionKernels, GaussianKernelStdMatchesItsSize) {
  for (double s : {1.0, 2.5, 6.0}) {
    // pixel integration adds the variance of a unit box, 1/12
    EXPECT_NEAR(second_moment_x(gaussian_kernel(s)), s * s + 1.0 / 12.0, 2e-3 * s * s) << s;
  }
  const cv::Mat k = gaussian_kernel(2.0);
  EXPECT_NEAR(k.at<float>(k.rows / 2, k.cols / 2 + 1), k.at<float>(k.rows / 2 + 1, k.cols / 2), 1e-9);
}

TEST(DefocusDiffusionPsf, IsTheConvolutionOfLensAndDiffusionPsfs) {
  // an asymmetric lens PSF: its mass, centroid shift and variances must add with the diffusion's
  cv::Mat lens(7, 7, CV_32FC1, cv::Scalar(0));
  lens.at<float>(3, 3) = 0.5f;
  lens.at<float>(3, 6) = 0.3f;
  lens.at<float>(1, 2) = 0.2f;
  const cv::Mat d = gaussian_kernel(1.5);
  const cv::Mat k = defocus_diffusion_psf(lens, d);
  ASSERT_EQ(k.rows, lens.rows + d.rows - 1);
  EXPECT_NEAR(cv::sum(k)[0], 1.0, 1e-5);
  auto moments = [](const cv::Mat& m, double& mx, double& vx) {
    const int h = m.cols / 2;
    double s = 0, s2 = 0;
    for (int y = 0; y < m.rows; ++y)
      for (int x = 0; x < m.cols; ++x) {
        s += m.at<float>(y, x) * (x - h);
        s2 += m.at<float>(y, x) * (x - h) * (x - h);
      }
    mx = s;
    vx = s2 - s * s;
  };
  double lm, lv, dm, dv, km, kv;
  moments(lens, lm, lv);
  moments(d, dm, dv);
  moments(k, km, kv);
  EXPECT_NEAR(km, lm + dm, 1e-4);
  EXPECT_NEAR(kv, lv + dv, 1e-3);
  // a delta lens PSF leaves the diffusion kernel unchanged
  cv::Mat delta(1, 1, CV_32FC1, cv::Scalar(1.0f));
  EXPECT_LT(cv::norm(defocus_diffusion_psf(delta, d), d, cv::NORM_INF), 1e-7);
}

}  // namespace
}  // namespace psfcam::optics
