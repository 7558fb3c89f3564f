#pragma once
// Scoring a sweep result against the simulator's truth: the in-focus index within ±1 frame on all
// and on textured pixels, the all-in-focus PSNR against the sharp texture, and the mean confidence
// where the index is right and where it is wrong. Shared by
// tests/unit/pipeline_sweep/sweep_simulator_test.cpp, bench/sweep_scenes.cpp and
// bench/sweep_bench.cpp. Header-only; include dir tests/support.
//
// The pipeline registers every frame onto the middle one (StabiliseParams::reference_frame = -1),
// so its maps are scored on that frame's pixel grid: the truth index follows each scene point
// through a shaken sweep, and the sharp texture is the middle frame's page. An 8 px border is left
// out (reflected borders of the window filters). "Textured" everywhere here: the sharp texture's
// variance over 7×7 is above 1e-4 (std 0.01 of full scale).

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>

#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"
#include "psfcam/sim/simulate.hpp"

namespace psfcam::sweep_score {

struct SceneScore {
  double within1_all = 0, within1_textured = 0, psnr_db = 0;
  double confidence_right = 0, confidence_wrong = 0;  // mean confidence where ±1 holds / fails
  // Share within ±1 of the pixels with confidence ≥ 0.5 and of those below (the independent
  // suite's split, eval/score.py); 1 where a side is empty.
  double right_if_confident = 1, right_if_unsure = 1;
};

// Scores maps against a truth index (CV_32F, NaN = no truth) and the sharp texture on the same
// grid, leaving out `border` px. `fit_gain`: compare the all-in-focus image after the
// least-squares gain and offset that map it onto the sharp texture (frames in sensor units);
// otherwise both are in the same units. Without a confidence map the confidence means are 0.
inline SceneScore score_maps(const pipeline::sweep::SweepResult& r, const cv::Mat& truth,
                             const cv::Mat& sharp, int border, bool fit_gain) {
  cv::Mat mean, sq;
  cv::blur(sharp, mean, {7, 7});
  cv::blur(sharp.mul(sharp), sq, {7, 7});
  const cv::Mat var = sq - mean.mul(mean);
  const int b = border;
  double gain = 1.0, offset = 0.0;
  if (fit_gain) {
    double sa = 0, sb = 0, saa = 0, sab = 0, n = 0;
    for (int y = b; y < truth.rows - b; ++y)
      for (int x = b; x < truth.cols - b; ++x) {
        const double a = r.all_in_focus.at<float>(y, x), t = std::min(1.0f, sharp.at<float>(y, x));
        sa += a;
        sb += t;
        saa += a * a;
        sab += a * t;
        n += 1;
      }
    gain = (n * sab - sa * sb) / std::max(1e-12, n * saa - sa * sa);
    offset = (sb - gain * sa) / n;
  }
  const bool with_confidence = !r.confidence.empty();
  int all = 0, ok_all = 0, tex = 0, ok_tex = 0;
  double se = 0, conf_ok = 0, conf_bad = 0;
  int hi = 0, ok_hi = 0, lo = 0, ok_lo = 0;
  for (int y = b; y < truth.rows - b; ++y)
    for (int x = b; x < truth.cols - b; ++x) {
      const float t = truth.at<float>(y, x);
      if (std::isnan(t)) continue;
      const float e = r.index.at<float>(y, x);
      const bool ok = !std::isnan(e) && std::abs(e - t) <= 1.0f;
      const bool textured = var.at<float>(y, x) > 1e-4f;
      ++all;
      ok_all += ok;
      tex += textured;
      ok_tex += ok && textured;
      if (with_confidence) {
        const float c = r.confidence.at<float>(y, x);
        (ok ? conf_ok : conf_bad) += c;
        (c >= 0.5f ? hi : lo) += 1;
        (c >= 0.5f ? ok_hi : ok_lo) += ok;
      }
      const float target = fit_gain ? std::min(1.0f, sharp.at<float>(y, x)) : sharp.at<float>(y, x);
      const double d = gain * r.all_in_focus.at<float>(y, x) + offset - target;
      se += d * d;
    }
  return {all ? static_cast<double>(ok_all) / all : 0,   tex ? static_cast<double>(ok_tex) / tex : 0,
          all ? 10.0 * std::log10(1.0 / (se / all)) : 0, ok_all ? conf_ok / ok_all : 0,
          all > ok_all ? conf_bad / (all - ok_all) : 0,  hi ? static_cast<double>(ok_hi) / hi : 1.0,
          lo ? static_cast<double>(ok_lo) / lo : 1.0};
}

// A simulated session's result, on the reference (middle) frame's grid with an 8 px border.
inline SceneScore score(const pipeline::sweep::SweepResult& r, const sim::SimulatedSession& s) {
  const int reference = static_cast<int>(s.frames.size()) / 2;
  const cv::Mat truth = sim::in_focus_index_in_frame(s, reference);
  const cv::Mat sharp = s.sharp.size() > 1 ? s.sharp[static_cast<std::size_t>(reference)] : s.sharp.front();
  return score_maps(r, truth, sharp, 8, true);
}

}  // namespace psfcam::sweep_score
