"""Scores of the evaluation (each against the renderer's exact ground truth)."""

import math

import numpy as np
from scipy import ndimage

BORDER = 16  # px left out on every side: warps and FFT padding touch the frame's edge


def inner(a, border=BORDER):
    return a[border:a.shape[0] - border, border:a.shape[1] - border]


def psnr(result, sharp):
    """PSNR (peak = full scale) of result against sharp after one least-squares gain."""
    r, s = inner(result).astype(np.float64), np.clip(inner(sharp), 0.0, 1.0)
    ok = np.isfinite(r)
    g = float((r[ok] * s[ok]).sum() / max(1e-12, (s[ok] * s[ok]).sum()))
    mse = float(np.mean((r[ok] / g - s[ok]) ** 2)) if g > 0 else float("inf")
    return 10.0 * math.log10(1.0 / mse) if mse > 0 else float("inf")


def index_scores(est, truth, conf=None, tol=1.0):
    """Fraction of valid pixels within ±tol, MAE, coverage, and the confidence split."""
    e, t = inner(est), inner(truth)
    valid = np.isfinite(e) & np.isfinite(t)
    err = np.abs(e - t)
    right = valid & (err <= tol)
    out = {"within": float(right.sum() / max(1, valid.sum())), "mae": float(err[valid].mean()) if valid.any() else
           float("nan"), "coverage": float(valid.mean())}
    if conf is not None:
        out.update(confidence_split(inner(conf), right, valid))
    return out


def confidence_split(conf, right, valid):
    hi = valid & np.isfinite(conf) & (conf >= 0.5)
    lo = valid & ~(np.isfinite(conf) & (conf >= 0.5))
    acc_hi = float(right[hi].mean()) if hi.any() else float("nan")
    acc_lo = float(right[lo].mean()) if lo.any() else float("nan")
    return {"conf_hi_acc": acc_hi, "conf_lo_acc": acc_lo, "conf_hi_share": float(hi.sum() / max(1, valid.sum())),
            "conf_ratio": acc_hi / acc_lo if acc_lo and acc_lo > 0 else float("inf"),
            "calibration_bins": calibration_bins(conf, right, valid)}


CALIBRATION_BINS = 10


def calibration_bins(conf, right, valid, bins=CALIBRATION_BINS):
    """Per equal-width confidence bin: [pixels, Σ confidence, Σ right] of the valid pixels with a known
    confidence. Sums, so that the scenes of a method pool by adding them (ece, reliability)."""
    ok = valid & np.isfinite(conf)
    c = np.clip(conf[ok], 0.0, 1.0)
    b = np.minimum((c * bins).astype(int), bins - 1)
    return [[float(x) for x in v] for v in zip(np.bincount(b, minlength=bins), np.bincount(b, weights=c, minlength=bins),
                                               np.bincount(b, weights=right[ok].astype(float), minlength=bins))]


def pool_bins(rows):
    """The bins of several rows added up."""
    total = np.zeros((CALIBRATION_BINS, 3))
    for r in rows:
        if r.get("calibration_bins"):
            total += np.asarray(r["calibration_bins"], dtype=float)
    return total


def ece(bins):
    """Expected calibration error Σ_b n_b/N · |accuracy_b − mean confidence_b| of pooled bins."""
    b = np.asarray(bins, dtype=float)
    n = b[:, 0].sum()
    return float(np.abs(b[:, 2] - b[:, 1]).sum() / n) if n > 0 else float("nan")


def depth_rmse(est, truth):
    e, t = inner(est), inner(truth)
    valid = np.isfinite(e) & np.isfinite(t)
    return float(np.sqrt(np.mean((e[valid] - t[valid]) ** 2))) if valid.any() else float("nan")


def card_scores(depth_est, card_id, depths, erode=15):
    """Per card: median estimated depth over its visible region (eroded by `erode` px, the border
    left out) minus the truth; the common bias is the mean of the signed errors."""
    errs = []
    keep = np.zeros(card_id.shape, bool)
    keep[BORDER:-BORDER, BORDER:-BORDER] = True
    for k, z in enumerate(depths):
        m = ndimage.binary_erosion(card_id == k, iterations=erode) & keep & np.isfinite(depth_est)
        errs.append(float(np.median(depth_est[m]) - z) if m.sum() > 50 else float("nan"))
    e = np.asarray(errs)
    ok = np.isfinite(e)
    return {"errors_mm": errs, "max_abs_mm": float(np.max(np.abs(e[ok]))) if ok.any() else float("nan"),
            "bias_mm": float(np.mean(e[ok])) if ok.any() else float("nan"),
            "cards_found": int(ok.sum()), "ordered": bool(ok.all() and np.all(np.diff(
                [np.nan if not np.isfinite(x) else x + z for x, z in zip(errs, depths)]) < 0))}


def median(values):
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


# ---- where the misses are: pixel classes from the truth ----
EDGE_RADIUS = 10  # px: half the coded pair's 21 px window; the sweep's (2r+1) = 11 px box sits inside it
FLAT_WINDOW = 11  # px: the sweep's aggregation box at its default r = 5
FLAT_STD = 0.01   # local std of the sharp image below which a pixel counts as textureless (of full scale)


def pixel_classes(truth, sharp, jump):
    """Masks over the inner frame: `edge` within EDGE_RADIUS px of a depth edge of the truth (two
    neighbours differing by more than `jump`, or a known pixel beside an unknown one), `textureless`
    (outside the edge zone, the sharp image's std over FLAT_WINDOW² below FLAT_STD), `rest`."""
    t = np.asarray(truth, np.float64)
    known = np.isfinite(t)
    tt = np.where(known, t, 0.0)
    jumps = np.zeros(t.shape, bool)
    for axis in (0, 1):
        d = (np.abs(np.diff(tt, axis=axis)) > jump) | (np.diff(known.astype(np.int8), axis=axis) != 0)
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        jumps[tuple(lo)] |= d
        jumps[tuple(hi)] |= d
    edge = ndimage.distance_transform_edt(~jumps) <= EDGE_RADIUS if jumps.any() else np.zeros(t.shape, bool)
    s = np.clip(np.asarray(sharp, np.float64), 0.0, 1.0)
    mean = ndimage.uniform_filter(s, FLAT_WINDOW)
    std = np.sqrt(np.maximum(ndimage.uniform_filter(s * s, FLAT_WINDOW) - mean * mean, 0.0))
    flat = (std < FLAT_STD) & ~edge
    return {"edge": inner(edge), "textureless": inner(flat), "rest": inner(~edge & ~flat)}


def class_scores(est, truth, sharp, jump, tol=1.0, conf=None, depth_est=None, depth_truth=None):
    """Per pixel class (pixel_classes): valid pixels, those right within ±tol, those with confidence
    below 0.5 and how many of them are right, and (with depths) the squared depth error's sum."""
    classes = pixel_classes(truth, sharp, jump)
    e, t = inner(est), inner(truth)
    valid = np.isfinite(e) & np.isfinite(t)
    right = valid & (np.abs(np.where(valid, e - t, 0.0)) <= tol)
    low = None if conf is None else ~(np.isfinite(inner(conf)) & (inner(conf) >= 0.5))
    out = {}
    for name, m in classes.items():
        v = valid & m
        c = {"pixels": int(v.sum()), "right": int(right[v].sum())}
        if low is not None:
            c["low_conf"] = int((v & low).sum())
            c["low_conf_right"] = int((right & v & low).sum())
        if depth_est is not None and depth_truth is not None:
            de, dt = inner(depth_est), inner(depth_truth)
            dv = np.isfinite(de) & np.isfinite(dt) & m
            c["depth_pixels"] = int(dv.sum())
            c["depth_sq_err"] = float(np.sum((de[dv] - dt[dv]) ** 2))
        out[name] = c
    return out


def card_texture(clear, card_id, n_cards, erode=15, sigma=2.0):
    """Per card: the std of the clear image's high-pass (image − Gaussian of `sigma` px, the band the
    diffusion search reads) over its eroded visible region, in units of the image's full scale."""
    img = np.asarray(clear, np.float64)
    img = img / max(1e-12, float(np.nanmax(img)))
    hp = img - ndimage.gaussian_filter(img, sigma)
    keep = np.zeros(card_id.shape, bool)
    keep[BORDER:-BORDER, BORDER:-BORDER] = True
    out = []
    for k in range(n_cards):
        m = ndimage.binary_erosion(card_id == k, iterations=erode) & keep
        out.append(float(np.std(hp[m])) if m.sum() > 50 else float("nan"))
    return out
