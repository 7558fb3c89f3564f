"""Cross-check of the evaluation's renderer (eval/render.py) against psfcam's simulator (`psfcam
simulate`): a fronto-parallel plane with a real photograph, seen through the asymmetric coded
aperture pair-A, in front of and behind the focal plane, without noise. The blur that makes the
evaluation's rendering match the simulator's frame best must be the simulator's own truth blur, with
its sign: a drift of either renderer's conventions (blur sign, the 180° rotation behind focus, blur =
diameter of the pattern's full frame, pattern orientation) moves that best match away.

Run by ctest (label integration) with PSFCAM_BUILD_DIR set, or by hand:
PSFCAM_BUILD_DIR=build/default /usr/bin/python3 -m unittest -v eval/test_crosscheck.py
"""

import json
import os
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import tifffile
from scipy import signal

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import render  # noqa: E402
import scenes  # noqa: E402

SIZE = 128
PATTERN = os.path.join(HERE, "..", "config", "apertures", "pair-A.json")


def simulate(psfcam, out, texture, depth_m):
    args = [psfcam, "-q", "simulate", "plane", "--mode", "coded_single", "--rig", "sim-voicecoil", "--out", out,
            "--set", "width=%d" % SIZE, "--set", "height=%d" % SIZE, "--set", "texture=" + texture,
            "--set", "noise=none", "--set", "aperture=" + PATTERN, "--set", "depth_m=%g" % depth_m,
            "--set", "focus_m=1.0"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError("psfcam simulate failed: " + r.stdout + r.stderr)
    frame = tifffile.imread(os.path.join(out, "frames.tif")).astype(np.float64)
    frame = frame[0] if frame.ndim == 3 else frame
    sharp = tifffile.imread(os.path.join(out, "truth", "sharp.tif")).astype(np.float64)
    blur = tifffile.imread(os.path.join(out, "truth", "blur.tif")).astype(np.float64)
    return frame, sharp, float(np.median(blur))


def residual(frame, sharp, pattern, blur_px):
    """Relative RMS difference, over the interior, between the simulator's frame and the
    evaluation's rendering of `sharp` at `blur_px` after a least-squares gain and offset."""
    k = render.aperture_psf(pattern, blur_px)
    pad = k.shape[0] // 2 + 2
    ours = signal.fftconvolve(np.pad(sharp, pad, mode="symmetric"), k, mode="same")[pad:-pad, pad:-pad]
    m = 24
    a, b = ours[m:-m, m:-m].ravel(), frame[m:-m, m:-m].ravel()
    A = np.stack([a, np.ones_like(a)], axis=1)
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    return float(np.sqrt(np.mean((A @ coef - b) ** 2)) / np.std(b))


class RendererAgreesWithSimulator(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        build = os.environ.get("PSFCAM_BUILD_DIR", os.path.join(HERE, "..", "build", "default"))
        cls.psfcam = os.path.join(build, "tools", "psfcam")
        with open(PATTERN) as f:
            cls.pattern = np.asarray(json.load(f)["pattern"], dtype=np.float64)
        cls.tmp = tempfile.TemporaryDirectory()
        tex = scenes.photo("astronaut", (SIZE, SIZE), 0.05, 0.9)
        cls.texture = os.path.join(cls.tmp.name, "texture.tif")
        tifffile.imwrite(cls.texture, np.round(tex * 65535).astype(np.uint16))

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def check(self, depth_m, sign):
        frame, sharp, blur = simulate(self.psfcam, os.path.join(self.tmp.name, "s%g" % depth_m), self.texture,
                                      depth_m)
        self.assertEqual(np.sign(blur), sign, "the simulator's truth blur has the wrong sign")
        self.assertGreater(abs(blur), 6.0)
        # Candidates: the truth, its mirror (sign / 180° flip) and ±10 % in diameter.
        cand = {"truth": blur, "mirror": -blur, "larger": 1.1 * blur, "smaller": 0.9 * blur}
        res = {k: residual(frame, sharp, self.pattern, b) for k, b in cand.items()}
        # Tolerance: both renderers integrate the same piecewise-constant pattern over pixels (the
        # simulator by ≥ 32 sub-samples across the pattern, this one exactly) and the frame is
        # quantised to 12 bits; the residual at the truth measures 0.011 of the signal's std (the
        # simulator's sub-sampling of the pattern), so 0.03 leaves ~3× room. A flipped pattern
        # (measured 0.60) displaces the light by
        # 2 × 0.19·b ≈ 3 px per axis and a 10 % diameter error moves every edge of the PSF by
        # ≥ 0.4 px (measured 0.09): both give residuals several times larger, and the truth must
        # win by 2× (a 3 % diameter error already measures 0.026).
        self.assertLess(res["truth"], 0.03, res)
        for k in ("mirror", "larger", "smaller"):
            self.assertGreater(res[k], 2.0 * res["truth"], (k, res))

    def test_behind_the_focal_plane_the_pattern_is_rotated_and_blur_positive(self):
        self.check(1.5, 1.0)

    def test_in_front_of_the_focal_plane_the_pattern_is_upright_and_blur_negative(self):
        self.check(0.75, -1.0)


if __name__ == "__main__":
    unittest.main()
