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
