"""Baselines run beside psfcam in the evaluation, written here (no psfcam code): the
variance-of-Laplacian arg-max index, enfuse's all-in-focus image, and a brute-force search of the
diffusion size."""

import os
import subprocess
import tempfile

import numpy as np
import tifffile
from scipy import fft, ndimage

import render
import systems


def varlap_index(frames, window=9):
    """Shape from focus: arg-max over frames of the local variance of the Laplacian (window² box),
    sub-frame by a parabola through the maximum and its neighbours; frames as given (no
    registration). Returns (index, all-in-focus from the arg-max frame)."""
    stack = np.stack(frames).astype(np.float64)
    fm = []
    for f in stack:
        lap = ndimage.laplace(f)
        m = ndimage.uniform_filter(lap, window)
        fm.append(ndimage.uniform_filter(lap * lap, window) - m * m)
    fm = np.stack(fm)
    best = np.argmax(fm, axis=0)
    k = len(frames)
    lo = np.clip(best - 1, 0, k - 1)
    hi = np.clip(best + 1, 0, k - 1)
    take = lambda i: np.take_along_axis(fm, i[None], 0)[0]
    a, b, c = take(lo), take(best), take(hi)
    den = a - 2 * b + c
    off = np.where((best > 0) & (best < k - 1) & (den < 0), 0.5 * (a - c) / np.where(den == 0, 1, den), 0.0)
    aif = np.take_along_axis(stack, best[None], 0)[0]
    return best + np.clip(off, -0.5, 0.5), aif


def enfuse_allfocus(frames, bits):
    """enfuse (Debian `enfuse`) in its focus-stacking setting: contrast weight only, hard mask."""
    scale = 65535.0 / (2 ** bits - 1)
    with tempfile.TemporaryDirectory() as d:
        names = []
        for i, f in enumerate(frames):
            n = os.path.join(d, "f%03d.tif" % i)
            tifffile.imwrite(n, np.round(f.astype(np.float64) * scale).astype(np.uint16))
            names.append(n)
        out = os.path.join(d, "out.tif")
        cmd = ["enfuse", "--exposure-weight=0", "--saturation-weight=0", "--contrast-weight=1", "--hard-mask",
               "--contrast-window-size=5", "--compression=deflate", "-o", out] + names
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if r.returncode != 0 or not os.path.exists(out):
            raise RuntimeError("enfuse failed: " + r.stderr[-500:])
        img = tifffile.imread(out).astype(np.float64)
        if img.ndim == 3:
            img = img[..., 0]
        return img / 65535.0


def _dog(img, s1=1.0, s2=4.0):
    return ndimage.gaussian_filter(img, s1) - ndimage.gaussian_filter(img, s2)


def _gaussian_spectrum(std_px, shape):
    """rfft2 of the pixel-integrated Gaussian (render.gaussian_kernel) centred at the origin."""
    k = render.gaussian_kernel(std_px)
    n = k.shape[0] // 2
    pad = np.zeros(shape)
    pad[:k.shape[0], :k.shape[1]] = k
    pad = np.roll(pad, (-n, -n), axis=(0, 1))
    return fft.rfft2(pad.astype(np.float32))


def diffusion_bruteforce(clear, diffused, cfg=systems.DIFFUSION, sizes=None, window=25):
    """Brute force over diffusion sizes (2–12 px in 0.1 px steps): per pixel the size whose pixel-integrated
    Gaussian blur of the clear image best matches the diffused one after a DoG high-pass (window²
    box of the squared residual), gain from the image means, parabola through the best size and
    its neighbours; depth by eq 5.4 with the pixel's field angle. Returns depth (mm behind the
    diffuser)."""
    if sizes is None:
        sizes = np.arange(2.0, 12.0, 0.1)
    gain = diffused.mean() / clear.mean()
    m = 48
    c = np.pad(_dog(clear), m, mode="reflect").astype(np.float32)
    d2 = np.pad(_dog(diffused / gain), m, mode="reflect").astype(np.float32)
    C = fft.rfft2(c)
    best_e = np.full(c.shape, np.inf)
    best_i = np.zeros(c.shape, dtype=np.int64)
    left = np.zeros(c.shape, np.float32)
    right = np.zeros(c.shape, np.float32)
    prev = None
    for j, s in enumerate(sizes):
        e = ndimage.uniform_filter((fft.irfft2(C * _gaussian_spectrum(s, c.shape), c.shape) - d2) ** 2, window)
        just_after = best_i == j - 1
        right = np.where(just_after, e, right)
        better = e < best_e
        left = np.where(better, prev if prev is not None else e, left)
        best_e = np.where(better, e, best_e)
        best_i = np.where(better, j, best_i)
        prev = e
    n = len(sizes)
    den = left - 2 * best_e + right
    inner = (best_i > 0) & (best_i < n - 1) & (den > 0)
    off = np.where(inner, 0.5 * (left - right) / np.where(den == 0, 1, den), 0.0)
    r_px = (sizes[best_i] + np.clip(off, -0.5, 0.5) * (sizes[1] - sizes[0]))[m:-m, m:-m]
    lens = render.ThinLens(cfg["f_mm"], cfg["N"], cfg["pitch_um"])
    V = lens.sensor_distance(cfg["U_mm"])
    H, W = clear.shape
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    cos2 = 1.0 / (1.0 + ((yy - H / 2) ** 2 + (xx - W / 2) ** 2) * (lens.p / V) ** 2)
    r = r_px * lens.p
    tan_t = np.tan(np.radians(cfg["theta_deg"]))
    return r * cfg["U_mm"] * cos2 / (V * tan_t - r * cos2)  # eq 5.4
