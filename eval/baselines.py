"""Baselines run beside psfcam in the evaluation, written here (no psfcam code): the
variance-of-Laplacian arg-max index, enfuse's all-in-focus image, focus-stack's all-in-focus image
and depth map (when FOCUS_STACK names its binary), and a brute-force search of the diffusion size."""

import os
import shutil
import subprocess
import tempfile
import time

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


def write_frames(frames, bits, d, prefix="f"):
    """The sweep's frames as one 16-bit grey TIFF each (d/f000.tif, ...), the 12-bit data scaled to
    full range; the files enfuse and focus-stack read. Returns their paths in frame order."""
    scale = 65535.0 / (2 ** bits - 1)
    names = []
    for i, f in enumerate(frames):
        n = os.path.join(d, "%s%03d.tif" % (prefix, i))
        tifffile.imwrite(n, np.round(f.astype(np.float64) * scale).astype(np.uint16))
        names.append(n)
    return names


def enfuse_allfocus(frames, bits):
    """enfuse (Debian `enfuse`) in its focus-stacking setting: contrast weight only, hard mask."""
    with tempfile.TemporaryDirectory() as d:
        names = write_frames(frames, bits, d)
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


def focus_stack_binary():
    """The focus-stack binary named by the environment variable FOCUS_STACK (a path, or a name on
    PATH) as an absolute path, or None when the variable is not set."""
    b = os.environ.get("FOCUS_STACK")
    if not b:
        return None
    found = shutil.which(b)
    return os.path.abspath(found if found else b)


def focus_stack_index(depthmap, frames):
    """focus-stack's 8-bit depth map as a frame index (frame i = the i-th file on its command line).
    Its task_depthmap.cc scales the fitted index m (0 … K−1, K frames) to m·255/K + 255/K when
    K − 1 < 254 and to m·254/(K − 1) + 1 otherwise, keeping 0 for unknown, which the slanted plane
    confirms (eval/README.md); read as its manual puts it (0 = first image, 255 = last), frame m
    would come out (K − 1 − m)/K too far, nearly a whole frame at the first."""
    v = np.asarray(depthmap, dtype=np.float64)
    k = frames
    idx = v * k / 255.0 - 1.0 if k - 1 < 254 else (v - 1.0) * (k - 1) / 254.0
    return np.where(v > 0, idx, np.nan)


def _read_png(path):
    """A PNG as grey 0..1 (8- or 16-bit)."""
    from PIL import Image  # Debian python3-pil, a dependency of python3-matplotlib
    with Image.open(path) as im:
        a = np.asarray(im)
    top = 65535.0 if a.dtype == np.uint16 or a.max() > 255 else 255.0
    a = a.astype(np.float64) / top
    return a[..., :3].mean(axis=2) if a.ndim == 3 else a


def _locate(small, big):
    """(y, x) of the crop `small` inside `big`: the offset where they differ least (0 when the crop
    is a slice of big, as focus-stack's is), and that difference (mean |·|, 0..1 units)."""
    h, w = small.shape
    best = (np.inf, 0, 0)
    for oy in range(big.shape[0] - h + 1):
        for ox in range(big.shape[1] - w + 1):
            e = float(np.abs(big[oy:oy + h, ox:ox + w] - small).mean())
            if e < best[0]:
                best = (e, oy, ox)
    return (best[1], best[2]), best[0]


def _placed(small, big):
    """small put at its place in big's geometry, NaN elsewhere; (array, [y, x, h, w], difference)."""
    (oy, ox), e = _locate(small, big)
    out = np.full(big.shape, np.nan)
    out[oy:oy + small.shape[0], ox:ox + small.shape[1]] = small
    return out, [oy, ox, small.shape[0], small.shape[1]], e


def focus_stack_run(binary, frames, bits, out_dir, log=None):
    """focus-stack on the frames with its default settings (it aligns each frame to its neighbour,
    towards the middle frame, and crops its outputs to the area every aligned frame covers):
    `FOCUS_STACK --output=allfocus.png --depthmap=depthmap.png f000.tif ...`, timed. To score the
    crops in the middle frame's geometry, a second, untimed run adds `--nocrop` (the same pixels
    plus the extrapolated border) and each crop is put where it matches its uncropped image, the
    rest unknown. Returns (seconds of the default run, all-in-focus 0..1, depth-map values 0..255
    or None, {output: [y, x, h, w] of its crop}, the command as shown)."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {k: os.path.join(out_dir, k + ".png") for k in ("allfocus", "depthmap", "allfocus-nocrop",
                                                            "depthmap-nocrop")}
    for p in paths.values():
        if os.path.exists(p):
            os.remove(p)
    shown = "%s --output=%s --depthmap=%s f000.tif … f%03d.tif" % (binary, paths["allfocus"], paths["depthmap"],
                                                                   len(frames) - 1)
    with tempfile.TemporaryDirectory() as d:
        names = write_frames(frames, bits, d)
        runs = (("", [binary, "--output=" + paths["allfocus"], "--depthmap=" + paths["depthmap"]] + names),
                ("-nocrop", [binary, "--nocrop", "--output=" + paths["allfocus-nocrop"],
                             "--depthmap=" + paths["depthmap-nocrop"]] + names))
        secs = None
        for tag, cmd in runs:
            t = time.time()
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=d)
            took = time.time() - t
            secs = took if secs is None else secs
            if log:
                tail = (r.stdout + r.stderr).replace("\r", "\n").strip().splitlines()[-2:]
                with open(log, "a") as f:
                    f.write("$ %s\n%s\n(exit %d, %.1f s)\n\n" % (
                        shown if not tag else shown.replace(" --output", " --nocrop --output").replace(
                            ".png", "-nocrop.png"), "\n".join(tail), r.returncode, took))
            if r.returncode != 0 or not os.path.exists(paths["allfocus" + tag]):
                raise RuntimeError("focus-stack%s failed (exit %d): %s" % (
                    " --nocrop" if tag else "", r.returncode, (r.stdout + r.stderr)[-300:]))
    aif, crops = _read_png(paths["allfocus"]), {}
    aif, crops["allfocus"], e = _placed(aif, _read_png(paths["allfocus-nocrop"]))
    if e > 1e-3:
        raise RuntimeError("focus-stack's all-in-focus crop is not a slice of its --nocrop image (%.4f)" % e)
    depth = None
    if os.path.exists(paths["depthmap"]) and os.path.exists(paths["depthmap-nocrop"]):
        depth, crops["depthmap"], e = _placed(np.round(255.0 * _read_png(paths["depthmap"])),
                                              np.round(255.0 * _read_png(paths["depthmap-nocrop"])))
        if e > 0.5:
            raise RuntimeError("focus-stack's depth-map crop is not a slice of its --nocrop map (%.2f)" % e)
    return secs, aif, depth, crops, shown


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
