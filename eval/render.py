"""Forward renderer of the independent evaluation (numpy/scipy; no code shared with optics/, sim/
or pipeline/).

Conventions (the same text is in eval/README.md; this is the one place the code states them):

- Linear light. A layer's radiance 1.0 is a white surface; through the open aperture at the
  exposure of a system it fills `white_fill` of the sensor's full well.
- Blur size b: the signed diameter in pixels of the aperture pattern's *full frame* (the square the
  pattern fills) on the sensor. b > 0 for points behind the focal plane (farther than the focus
  distance): there the pattern appears rotated by 180°. b < 0 in front: the pattern as stored, row 0
  at the top of the image (y down), column 0 at the left.
- Thin lens, per frame: b = (A / p) · (s · (1/f − 1/z) − 1), A = f/N the aperture diameter, p the
  pixel pitch, s the lens–sensor distance, z the object distance (all in mm).
- PSF = the pattern scaled to |b| px, area-integrated over each pixel exactly (the pattern is
  piecewise constant per cell; the overlap of each cell with each pixel is computed in closed
  form), normalised to unit sum. A circular aperture is a disk inscribed in the frame, rasterised at
  64×64 cells with 16×16 supersampling per cell. The frame's centre is the chief ray: an off-centre
  pattern shifts the image by its light's centroid, as a real lens does.
- Focal sweep: the sensor moves uniformly during the exposure; a frame's PSF is the mean of the
  disk PSFs at every 1/32 px of blur over the blur's travel within the exposure (SweptDisk).
- Diffuser (thesis ch. 5): scene point Z mm behind a diffuser U mm in front of the lens; Gaussian
  scatter of angular std θ gives a pixel-integrated Gaussian kernel of std r = m·Z·tanθ/cos²α
  (eq 5.3, m = V/(Z + U), α the field angle of the pixel); the diffused image's PSF is the lens PSF
  convolved with it (prop. 5.2.2), and the diffuser passes F' = a·F + b (§5.3.1).
- Occlusion-aware layering: layers are composited back to front; each layer's per-pixel kernel
  parameter (inverse depth, or diffusion size) is split into levels with tent weights, at most
  0.5 px of blur (0.02 px of diffusion size) apart, and per level the layer's colour·α and its α
  are convolved with that level's PSF: I ← I·(1 − α⊗k) + (T·α)⊗k. Hidden parts of far layers are
  textured (no holes behind occluders). Frames that share the levels (a sweep, a pair) are
  rendered together, summing each frame's levels in the Fourier domain on the padded canvas.
- Hand shake and pair misregistration: a sub-pixel translation of the optical image (Fourier shift
  on the padded canvas) before the sensor. Truth is given in the reference frame's geometry.
- Sensor: electrons = signal · white_fill · full_well; Poisson shot noise, Gaussian read noise
  (std read_e), clipped at the full well; DN = round(e · (2^bits − 1)/full_well) clipped to
  [0, 2^bits − 1].
"""

import math

import numpy as np
from scipy import ndimage, signal
from scipy.special import erf

DISK_CELLS = 64


def disk_transmittance(radius_fraction=1.0, cells=DISK_CELLS, sub=16):
    """Inscribed disk of radius `radius_fraction` of the frame's half-width, area per cell."""
    t = (np.arange(cells * sub) + 0.5) / sub - cells / 2.0
    yy, xx = np.meshgrid(t, t, indexing="ij")
    inside = (xx * xx + yy * yy <= (radius_fraction * cells / 2.0) ** 2).astype(np.float64)
    return inside.reshape(cells, sub, cells, sub).mean(axis=(1, 3))


def _overlap(n_half, edges):
    """Length of overlap of pixel i (i = -n_half..n_half, spanning [i-.5, i+.5]) with cells."""
    px = np.arange(-n_half, n_half + 1, dtype=np.float64)
    lo = np.maximum(px[:, None] - 0.5, edges[None, :-1])
    hi = np.minimum(px[:, None] + 0.5, edges[None, 1:])
    return np.clip(hi - lo, 0.0, None)


def aperture_psf(transmittance, blur_px, n_half=None):
    """PSF of a pattern at signed blur `blur_px` (convention above), (2·n_half+1)² unit sum."""
    size = abs(float(blur_px))
    if n_half is None:
        n_half = int(math.ceil(size / 2.0 + 0.5))
    k = np.zeros((2 * n_half + 1, 2 * n_half + 1))
    if size < 1.0 / 16.0:
        k[n_half, n_half] = 1.0
        return k
    t = np.asarray(transmittance, dtype=np.float64)
    if blur_px > 0:
        t = t[::-1, ::-1]  # behind the focal plane: rotated 180°
    edges = -size / 2.0 + np.arange(t.shape[0] + 1) * size / t.shape[0]
    oy = _overlap(n_half, edges)
    edges_x = -size / 2.0 + np.arange(t.shape[1] + 1) * size / t.shape[1]
    ox = _overlap(n_half, edges_x)
    k = oy @ t @ ox.T
    s = k.sum()
    if s <= 0:
        k[:] = 0
        k[n_half, n_half] = 1.0
        return k
    return k / s


def swept_psf(transmittance, blur_px, travel_px, substeps):
    """Mean PSF while the blur moves uniformly over blur_px ± travel_px/2 during the exposure."""
    if substeps <= 1 or travel_px == 0:
        return aperture_psf(transmittance, blur_px)
    offs = (np.arange(substeps) + 0.5) / substeps - 0.5
    n_half = int(math.ceil((abs(blur_px) + abs(travel_px) / 2.0) / 2.0 + 0.5))
    return np.mean([aperture_psf(transmittance, blur_px + o * travel_px, n_half) for o in offs], axis=0)


class SweptDisk:
    """Swept PSFs of the circular aperture from a table of disk PSFs every 1/32 px of blur over
    ±max_blur: the mean over the table's entries within blur ± travel/2 (time-average of a uniform
    sensor motion, 32 samples per px of travel). Kernels share one size, (2·n_half+1)²."""

    STEP = 1.0 / 32.0

    def __init__(self, max_blur):
        self.max_blur = float(max_blur)
        self.n_half = int(math.ceil(self.max_blur / 2.0 + 1.0))
        disk = disk_transmittance()
        grid = np.arange(-self.max_blur, self.max_blur + self.STEP / 2, self.STEP)
        self.grid = grid
        self.table = np.stack([aperture_psf(disk, b, self.n_half) for b in grid]).astype(np.float32)

    def __call__(self, blur_px, travel_px):
        lo, hi = blur_px - abs(travel_px) / 2.0, blur_px + abs(travel_px) / 2.0
        if lo < -self.max_blur or hi > self.max_blur:
            raise ValueError("blur %.2f ± %.2f px beyond the table's ±%.1f px" % (blur_px, travel_px / 2, self.max_blur))
        i0 = int(np.searchsorted(self.grid, lo))
        i1 = max(i0 + 1, int(np.searchsorted(self.grid, hi)))
        return self.table[i0:i1].mean(axis=0, dtype=np.float64)


def gaussian_kernel(std_px):
    """Pixel-integrated 2-D Gaussian of std `std_px` (unit sum)."""
    if std_px < 1e-3:
        return np.ones((1, 1))
    n = int(math.ceil(4.5 * std_px)) + 1
    x = np.arange(-n, n + 1, dtype=np.float64)
    s = math.sqrt(2.0) * std_px
    w = 0.5 * (erf((x + 0.5) / s) - erf((x - 0.5) / s))
    w /= w.sum()
    return np.outer(w, w)


def convolve_kernels(a, b):
    return signal.convolve2d(a, b, mode="full")


class Layer:
    """One scene layer on the padded canvas: radiance T, coverage alpha, per-pixel kernel parameter."""

    def __init__(self, radiance, alpha, param):
        self.radiance = np.asarray(radiance, dtype=np.float64)
        self.alpha = np.asarray(alpha, dtype=np.float64)
        self.param = np.asarray(param, dtype=np.float64) * np.ones_like(self.alpha)


def _levels(param, alpha, step):
    """Tent-weighted depth levels of a layer: [(value, rows, cols, weights)], sparse."""
    ys, xs = np.nonzero(alpha > 0)
    if ys.size == 0:
        return []
    p = param[ys, xs]
    lo, hi = float(p.min()), float(p.max())
    if hi - lo < 1e-9:
        return [(lo, ys, xs, np.ones(ys.size))]
    n = max(1, int(math.ceil((hi - lo) / step)))
    pos = (p - lo) / (hi - lo) * n
    base = np.minimum(np.floor(pos).astype(np.int64), n - 1)
    frac = pos - base
    # each pixel contributes (1 - frac) to level base and frac to level base + 1
    lev = np.concatenate([base, base + 1])
    wts = np.concatenate([1.0 - frac, frac])
    yy, xx = np.concatenate([ys, ys]), np.concatenate([xs, xs])
    order = np.argsort(lev, kind="stable")
    lev, wts, yy, xx = lev[order], wts[order], yy[order], xx[order]
    cuts = np.searchsorted(lev, np.arange(n + 2))
    out = []
    for k in range(n + 1):
        a, b = cuts[k], cuts[k + 1]
        keep = wts[a:b] > 0
        if keep.any():
            out.append((lo + (hi - lo) * k / n, yy[a:b][keep], xx[a:b][keep], wts[a:b][keep]))
    return out


def _convolve_sparse(ys, xs, vals, kernel, shape):
    """Convolve the sparse image (ys, xs, vals) with kernel; returns (result, (Y0, Y1, X0, X1))."""
    r = kernel.shape[0] // 2
    Y0, Y1 = max(0, ys.min() - r), min(shape[0], ys.max() + 1 + r)
    X0, X1 = max(0, xs.min() - r), min(shape[1], xs.max() + 1 + r)
    src = np.zeros((Y1 - Y0, X1 - X0))
    src[ys - Y0, xs - X0] = vals
    if kernel.size == 1:
        return src * kernel[0, 0], (Y0, Y1, X0, X1)
    return signal.fftconvolve(src, kernel, mode="same"), (Y0, Y1, X0, X1)


def render_layers(layers, kernel_of, step):
    """Composite layers (back to front). kernel_of(param) gives the PSF for a level's parameter."""
    shape = layers[0].alpha.shape
    image = np.zeros(shape)
    cache = {}
    for layer in layers:
        col = np.zeros(shape)
        cov = np.zeros(shape)
        for value, ys, xs, w in _levels(layer.param, layer.alpha, step):
            key = round(value, 6)
            if key not in cache:
                cache[key] = kernel_of(value)
            kern = cache[key]
            aw = layer.alpha[ys, xs] * w
            c, (Y0, Y1, X0, X1) = _convolve_sparse(ys, xs, layer.radiance[ys, xs] * aw, kern, shape)
            a, _ = _convolve_sparse(ys, xs, aw, kern, shape)
            col[Y0:Y1, X0:X1] += c
            cov[Y0:Y1, X0:X1] += a
        image = image * (1.0 - np.clip(cov, 0.0, 1.0)) + col
    return image


def _spectrum_of_kernel(kernel, shape):
    """rfft2 of a small kernel placed with its centre at the origin of a `shape` canvas."""
    n = kernel.shape[0] // 2
    pad = np.zeros(shape)
    pad[:kernel.shape[0], :kernel.shape[1]] = kernel
    return np.fft.rfft2(np.roll(pad, (-n, -n), axis=(0, 1)))


def render_stack(layers, kernel_fns, step, layer_shifts=None):
    """Composite the same layers into several frames whose PSFs differ (one kernel function per
    frame, taking a level's parameter), as render_layers does for one frame. The levels are shared
    by the frames, so each level is transformed once; each frame's levels are summed in the Fourier
    domain (circular convolution on the canvas: its margin must exceed the largest kernel radius).
    layer_shifts[j][i] = (dy, dx) moves layer j in frame i (a moving object)."""
    shape = layers[0].alpha.shape
    n = len(kernel_fns)
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.rfftfreq(shape[1])[None, :]
    images = [np.zeros(shape) for _ in range(n)]
    for j, layer in enumerate(layers):
        col = [0j] * n
        cov = [0j] * n
        for value, ys, xs, w in _levels(layer.param, layer.alpha, step):
            aw = np.zeros(shape)
            aw[ys, xs] = layer.alpha[ys, xs] * w
            fc, fa = np.fft.rfft2(aw * layer.radiance), np.fft.rfft2(aw)
            for i, kf in enumerate(kernel_fns):
                k = _spectrum_of_kernel(kf(value), shape)
                if layer_shifts is not None and layer_shifts[j] is not None:
                    dy, dx = layer_shifts[j][i]
                    k = k * np.exp(-2j * np.pi * (ky * dy + kx * dx))
                col[i] = col[i] + fc * k
                cov[i] = cov[i] + fa * k
        for i in range(n):
            if isinstance(col[i], complex):
                continue
            c = np.fft.irfft2(col[i], shape)
            a = np.clip(np.fft.irfft2(cov[i], shape), 0.0, 1.0)
            images[i] = images[i] * (1.0 - a) + c
    return images


def shift_image(img, dy, dx):
    """Sub-pixel translation by (dy, dx) px (content moves down/right for positive values)."""
    if dy == 0 and dx == 0:
        return img
    f = np.fft.fft2(img)
    return np.real(np.fft.ifft2(ndimage.fourier_shift(f, (dy, dx))))


def crop(img, margin):
    return img[margin:img.shape[0] - margin, margin:img.shape[1] - margin]


def sensor(signal_img, rng, full_well, read_e, bits, white_fill):
    """Poisson–Gaussian noise, full-well clip and quantisation; returns uint16 DN."""
    e = np.clip(signal_img, 0.0, None) * white_fill * full_well
    e = rng.poisson(e).astype(np.float64) + rng.normal(0.0, read_e, e.shape)
    e = np.clip(e, 0.0, full_well)
    top = 2 ** bits - 1
    return np.clip(np.round(e * top / full_well), 0, top).astype(np.uint16)


def noise_sigma(full_well, read_e, level):
    """Noise std (fraction of full scale) at a signal `level` of full scale."""
    return math.sqrt(level * full_well + read_e ** 2) / full_well


class ThinLens:
    """Thin lens with focal length f_mm, f-number, pixel pitch; blur per the convention above."""

    def __init__(self, f_mm, f_number, pitch_um):
        self.f = f_mm
        self.N = f_number
        self.p = pitch_um / 1000.0

    @property
    def aperture_mm(self):
        return self.f / self.N

    def sensor_distance(self, z_mm):
        return 1.0 / (1.0 / self.f - 1.0 / z_mm)

    def focus_of(self, s_mm):
        return 1.0 / (1.0 / self.f - 1.0 / s_mm)

    def blur_px(self, s_mm, z_mm):
        return self.aperture_mm / self.p * (s_mm * (1.0 / self.f - 1.0 / np.asarray(z_mm, dtype=np.float64)) - 1.0)

    def depth_of_blur(self, s_mm, b_px):
        return 1.0 / (1.0 / self.f - (np.asarray(b_px) * self.p / self.aperture_mm + 1.0) / s_mm)
