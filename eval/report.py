"""Tables and pictures of the evaluation: the printed table, docs/results/realdata.md and the
truth | result | error pictures under docs/results/realdata/."""

import datetime
import io
import math
import os
import platform
import subprocess

import numpy as np

import matplotlib

matplotlib.use("Agg")
from matplotlib import cm  # noqa: E402
from matplotlib import pyplot as plt  # noqa: E402

import score  # noqa: E402

PANEL = 160  # px per panel side in the pictures
FOCUS_STACK = "focus-stack"  # the sweep system run_eval.py adds when FOCUS_STACK names its binary
TARGETS = {"sweep_within": 0.95, "sweep_mae": 0.4, "sweep_psnr": 40.0, "pair_within": 0.85, "pair_rmse_ratio": 0.5,
           "card_mm": 0.05, "bias_mm": 0.02, "conf_ratio": 2.0}


def _panel(img, lo, hi, cmap):
    a = np.nan_to_num((np.asarray(img, float) - lo) / max(1e-9, hi - lo), nan=-1.0)
    step = max(1, int(math.ceil(a.shape[0] / PANEL)))
    a = a[::step, ::step]
    rgb = getattr(cm, cmap)(np.clip(a, 0, 1))[..., :3]
    rgb[a < 0] = 0.5  # unknown: grey
    return rgb


def _strip(panels):
    h = max(p.shape[0] for p in panels)
    gap = np.ones((h, 4, 3))
    row = []
    for p in panels:
        row += [p, gap]
    buf = io.BytesIO()
    plt.imsave(buf, np.concatenate(row[:-1], axis=1), format="png")
    return buf.getvalue()


def sweep_picture(name, truth, est, frames):
    err = np.abs(est - truth) if est is not None else np.full(truth.shape, np.nan)
    return _strip([_panel(truth, 0, frames - 1, "viridis"),
                   _panel(est if est is not None else truth * np.nan, 0, frames - 1, "viridis"),
                   _panel(err, 0, 3, "magma")])


def pair_picture(name, truth, est):
    lo, hi = float(np.nanmin(truth)) - 2, float(np.nanmax(truth)) + 2
    err = np.abs(est - truth) if est is not None else np.full(truth.shape, np.nan)
    return _strip([_panel(truth, lo, hi, "viridis"), _panel(est if est is not None else truth * np.nan, lo, hi,
                                                             "viridis"), _panel(err, 0, 3, "magma")])


def diffusion_picture(name, truth, est):
    lo, hi = float(np.min(truth)) - 0.3, float(np.max(truth)) + 0.3
    err = np.abs(est - truth) if est is not None else np.full(truth.shape, np.nan)
    return _strip([_panel(truth, lo, hi, "viridis"), _panel(est if est is not None else truth * np.nan, lo, hi,
                                                             "viridis"), _panel(err, 0, 0.15, "magma")])


def _f(v, fmt="%.3f"):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt % v


def _rows(results, method):
    return [r for s in results.get(method, []) for r in s["rows"]]


def _systems(rows):
    seen = []
    for r in rows:
        if r["system"] not in seen:
            seen.append(r["system"])
    return seen


def _med(rows, system, key):
    return score.median([r.get(key) for r in rows if r["system"] == system and r.get("ok")])


def sweep_tables(results):
    rows = _rows(results, "sweep")
    out = ["| scene | system | ±1 frame | index MAE | AIF PSNR dB | conf ≥ 0.5 / < 0.5 right | s |", "|---" * 7 + "|"]
    for r in rows:
        out.append("| %s | %s | %s | %s | %s | %s / %s | %s |" % (
            r["scene"], r["system"], _f(r.get("within")), _f(r.get("mae")), _f(r.get("psnr"), "%.1f"),
            _f(r.get("conf_hi_acc")), _f(r.get("conf_lo_acc")), _f(r.get("seconds"), "%.1f")))
    med = ["| **median** | system | ±1 frame | index MAE | AIF PSNR dB | conf ratio |", "|---" * 6 + "|"]
    for s in _systems(rows):
        med.append("| | %s | %s | %s | %s | %s |" % (s, _f(_med(rows, s, "within")), _f(_med(rows, s, "mae")),
                                                     _f(_med(rows, s, "psnr"), "%.1f"), _f(_med(rows, s, "conf_ratio"),
                                                                                            "%.2f")))
    return out, med


def pair_tables(results):
    rows = _rows(results, "pair")
    out = ["| scene | system | blur ±1 px | blur MAE px | depth RMSE mm | AIF PSNR dB | conf ≥ 0.5 / < 0.5 right | s |",
           "|---" * 8 + "|"]
    for r in rows:
        out.append("| %s | %s | %s | %s | %s | %s | %s / %s | %s |" % (
            r["scene"], r["system"], _f(r.get("within")), _f(r.get("mae"), "%.2f"),
            _f(1000 * r["depth_rmse_m"] if r.get("depth_rmse_m") is not None else None, "%.0f"),
            _f(r.get("psnr"), "%.1f"), _f(r.get("conf_hi_acc")), _f(r.get("conf_lo_acc")), _f(r.get("seconds"), "%.1f")))
    med = ["| **median** | system | blur ±1 px | depth RMSE mm | AIF PSNR dB | conf ratio |", "|---" * 6 + "|"]
    for s in _systems(rows):
        rm = _med(rows, s, "depth_rmse_m")
        med.append("| | %s | %s | %s | %s | %s |" % (s, _f(_med(rows, s, "within")), _f(1000 * rm, "%.0f"),
                                                     _f(_med(rows, s, "psnr"), "%.1f"), _f(_med(rows, s, "conf_ratio"),
                                                                                            "%.2f")))
    return out, med


def diffusion_tables(results):
    rows = _rows(results, "diffusion")
    out = ["| scene | system | per-card error mm (bottom → top) | max abs mm | common bias mm | in order | "
           "conf ≥ 0.5 / < 0.5 right | s |", "|---" * 8 + "|"]
    for r in rows:
        errs = " ".join(_f(e, "%+.3f") for e in r.get("errors_mm", []))
        out.append("| %s | %s | %s | %s | %s | %s | %s / %s | %s |" % (
            r["scene"], r["system"], errs or "—", _f(r.get("max_abs_mm")), _f(r.get("bias_mm"), "%+.3f"),
            {True: "yes", False: "no"}.get(r.get("ordered"), "—"), _f(r.get("conf_hi_acc")), _f(r.get("conf_lo_acc")),
            _f(r.get("seconds"), "%.1f")))
    med = ["| **median** | system | max abs card error mm | common bias mm | conf ratio |", "|---" * 5 + "|"]
    for s in _systems(rows):
        med.append("| | %s | %s | %s | %s |" % (s, _f(_med(rows, s, "max_abs_mm")), _f(_med(rows, s, "bias_mm"), "%+.3f"),
                                                _f(_med(rows, s, "conf_ratio"), "%.2f")))
    return out, med


# The default system of each method, whose confidence is calibrated.
CALIBRATED = (("sweep", "Focal sweep", "psfcam", "±1 frame"), ("pair", "Coded pair", "coded pair-A/B", "±1 px"),
              ("diffusion", "Depth from diffusion", "psfcam", "±0.05 mm"))
ECE_TARGET = 0.05


def _pooled(rows, system):
    return score.pool_bins([r for r in rows if r["system"] == system and r.get("ok")])


def _ece_target(label, rows, system):
    e = score.ece(_pooled(rows, system))
    return ("%s confidence ECE ≤ %.2f (all scenes' pixels)" % (label, ECE_TARGET), e, e <= ECE_TARGET)


def calibration_lines(results):
    """The calibration of each method's default confidence on the suite: ECE and the 0.5 split, pooled."""
    out = ["| method | right means | ECE | pixels ≥ 0.5 | right among them | right below 0.5 | mean confidence | right |",
           "|---" * 8 + "|"]
    for key, title, system, right in CALIBRATED:
        rows = _rows(results, key)
        if not rows:
            continue
        b = _pooled(rows, system)
        n = b[:, 0].sum()
        if n == 0:
            continue
        hi = b[score.CALIBRATION_BINS // 2:]
        lo = b[:score.CALIBRATION_BINS // 2]
        out.append("| %s | %s | %s | %s | %s | %s | %s | %s |" % (
            title, right, _f(score.ece(b)), _f(hi[:, 0].sum() / n), _f(hi[:, 2].sum() / max(1, hi[:, 0].sum())),
            _f(lo[:, 2].sum() / lo[:, 0].sum() if lo[:, 0].sum() > 0 else float("nan")), _f(b[:, 1].sum() / n),
            _f(b[:, 2].sum() / n)))
    return out


def calibration_picture(results):
    """Reliability diagrams: accuracy against mean confidence per bin, pooled over each method's scenes."""
    methods = [m for m in CALIBRATED if _rows(results, m[0])]
    if not methods:
        return None
    fig, axes = plt.subplots(1, len(methods), figsize=(3.6 * len(methods), 3.6), squeeze=False)
    for ax, (key, title, system, right) in zip(axes[0], methods):
        b = _pooled(_rows(results, key), system)
        ok = b[:, 0] > 0
        conf, acc, n = b[ok, 1] / b[ok, 0], b[ok, 2] / b[ok, 0], b[ok, 0]
        ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--")
        ax.bar((np.arange(score.CALIBRATION_BINS)[ok] + 0.5) / score.CALIBRATION_BINS, n / n.sum(),
               width=0.9 / score.CALIBRATION_BINS, color="0.85", label="share of pixels")
        ax.plot(conf, acc, "o-", color="C0", label="measured")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("confidence (bin mean)")
        ax.set_ylabel("right (%s)" % right)
        ax.set_title("%s: ECE %.3f" % (title, score.ece(b)), fontsize=10)
        ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def targets(results):
    """Issue targets on the defaults: list of (target, value, held)."""
    out = []
    sw = _rows(results, "sweep")
    if sw:
        w, m, p = _med(sw, "psfcam", "within"), _med(sw, "psfcam", "mae"), _med(sw, "psfcam", "psnr")
        others = [s for s in _systems(sw) if s != "psfcam" and not s.startswith("oracle")]
        # Every other system with a finite median is a baseline here: DoG, variance of Laplacian,
        # enfuse and, when FOCUS_STACK is set, focus-stack. The best of each is named.
        best_w = max(((_med(sw, s, "within"), s) for s in others if np.isfinite(_med(sw, s, "within"))),
                     default=(float("nan"), "none"))
        best_p = max(((_med(sw, s, "psnr"), s) for s in others if np.isfinite(_med(sw, s, "psnr"))),
                     default=(float("nan"), "none"))
        out += [("sweep ±1 frame ≥ 0.95", w, w >= 0.95), ("sweep index MAE ≤ 0.4", m, m <= 0.4),
                ("sweep AIF PSNR ≥ 40 dB", p, p >= 40.0),
                ("sweep ahead of every baseline (±1; AIF PSNR)", "%.3f vs %.3f (%s); %.1f vs %.1f (%s)" % (
                    w, best_w[0], best_w[1], p, best_p[0], best_p[1]), w > best_w[0] and p > best_p[0]),
                ("sweep confidence ratio ≥ 2", _med(sw, "psfcam", "conf_ratio"), _med(sw, "psfcam", "conf_ratio") >= 2),
                _ece_target("sweep", sw, "psfcam")]
    pr = _rows(results, "pair")
    if pr:
        w = _med(pr, "coded pair-A/B", "within")
        rc, rcirc = _med(pr, "coded pair-A/B", "depth_rmse_m"), _med(pr, "circular pair 1.5", "depth_rmse_m")
        cr = _med(pr, "coded pair-A/B", "conf_ratio")
        out += [("coded pair blur ±1 px ≥ 0.85", w, w >= 0.85),
                ("coded depth RMSE ≤ ½ circular pair's", "%.0f vs %.0f mm" % (1000 * rc, 1000 * rcirc), rc <= 0.5 * rcirc),
                ("coded pair confidence ratio ≥ 2", cr, cr >= 2), _ece_target("coded pair", pr, "coded pair-A/B")]
    df = _rows(results, "diffusion")
    if df:
        mx = max((r.get("max_abs_mm", float("nan")) for r in df if r["system"] == "psfcam" and r.get("ok")),
                 default=float("nan"))
        b = _med(df, "psfcam", "bias_mm")
        cr = _med(df, "psfcam", "conf_ratio")
        out += [("diffusion every card within 0.05 mm (worst scene)", mx, mx <= 0.05),
                ("diffusion common bias ≤ 0.02 mm (median)", b, abs(b) <= 0.02),
                ("diffusion confidence ratio ≥ 2", cr, cr >= 2), _ece_target("diffusion", df, "psfcam")]
    return out


# ---- where the defaults miss (score.class_scores) ----
CLASS_NAMES = (("edge", "depth-edge zone (≤ %d px from a jump in the truth)" % score.EDGE_RADIUS),
               ("textureless", "textureless (sharp image's std < %.2f over %d²)" % (score.FLAT_STD, score.FLAT_WINDOW)),
               ("rest", "the rest"))


def _class_sums(rows, system):
    """Each class's counts summed over the system's scenes."""
    out = {}
    for r in rows:
        if r["system"] != system or not r.get("ok") or "classes" not in r:
            continue
        for name, c in r["classes"].items():
            acc = out.setdefault(name, {})
            for k, v in c.items():
                acc[k] = acc.get(k, 0) + v
    return out


def _outside_edges(rows, system):
    """Per scene: the share right and the depth RMSE over the pixels outside the depth-edge zone; medians."""
    within, rmse = [], []
    for r in rows:
        if r["system"] != system or not r.get("ok") or "classes" not in r:
            continue
        c = [r["classes"][k] for k in ("textureless", "rest")]
        n = sum(x["pixels"] for x in c)
        within.append(sum(x["right"] for x in c) / n if n else float("nan"))
        dn = sum(x.get("depth_pixels", 0) for x in c)
        rmse.append(np.sqrt(sum(x.get("depth_sq_err", 0.0) for x in c) / dn) if dn else float("nan"))
    return score.median(within), score.median(rmse)


def miss_lines(results):
    """Pooled over each method's scenes: each pixel class's share, accuracy, share of the misses and
    the confidence below 0.5 in it."""
    out = ["| method | pixels | share | right | share of the misses | confidence < 0.5 | right among those |",
           "|---" * 7 + "|"]
    for key, title, system, _ in CALIBRATED[:2]:
        sums = _class_sums(_rows(results, key), system)
        total = sum(c["pixels"] for c in sums.values())
        misses = sum(c["pixels"] - c["right"] for c in sums.values())
        for name, label in CLASS_NAMES:
            c = sums.get(name)
            if not c or not total:
                continue
            out.append("| %s | %s | %s | %s | %s | %s | %s |" % (
                title, label, _f(c["pixels"] / total), _f(c["right"] / max(1, c["pixels"])),
                _f((c["pixels"] - c["right"]) / max(1, misses)), _f(c.get("low_conf", 0) / max(1, c["pixels"])),
                _f(c.get("low_conf_right", 0) / c["low_conf"] if c.get("low_conf") else float("nan"))))
    return out


def _worst_card(rows):
    """The default's worst card over the scenes: (scene, card, error, its texture, the median texture
    of every card, the brute-force search's error on it)."""
    worst = None
    for r in rows:
        if r["system"] != "psfcam" or not r.get("ok"):
            continue
        for k, e in enumerate(r.get("errors_mm", [])):
            if e is not None and np.isfinite(e) and (worst is None or abs(e) > abs(worst[2])):
                worst = (r["scene"], k, e, r.get("card_texture", [float("nan")] * (k + 1))[k])
    if worst is None:
        return None
    textures = [t for r in rows if r["system"] == "psfcam" for t in r.get("card_texture", []) if np.isfinite(t)]
    bf = next((r for r in rows if r["system"] == "brute-force size search" and r["scene"] == worst[0]), {})
    bf_err = (bf.get("errors_mm") or [float("nan")] * (worst[1] + 1))[worst[1]]
    return worst + (float(np.median(textures)) if textures else float("nan"), bf_err)


def miss_causes(results):
    """Why each missed target misses, from the class scores: {target name: sentence}."""
    why = {}
    sw, pr, df = _rows(results, "sweep"), _rows(results, "pair"), _rows(results, "diffusion")
    if sw:
        s = _class_sums(sw, "psfcam")
        n = sum(c["pixels"] for c in s.values()) or 1
        m = sum(c["pixels"] - c["right"] for c in s.values()) or 1
        part = ["%s: %.0f %% of the pixels, right on %.3f, %.0f %% of the misses" % (
            label.split(" (")[0], 100 * s[k]["pixels"] / n, s[k]["right"] / max(1, s[k]["pixels"]),
            100 * (s[k]["pixels"] - s[k]["right"]) / m) for k, label in CLASS_NAMES if k in s]
        why["sweep ±1 frame ≥ 0.95"] = "; ".join(part)
        lo = sum(c.get("low_conf", 0) for c in s.values())
        lr = sum(c.get("low_conf_right", 0) for c in s.values())
        flat = s.get("textureless", {}).get("low_conf", 0)
        why["sweep confidence ratio ≥ 2"] = (
            "only %.1f %% of the pixels fall below 0.5 and %.0f %% of those are right; %.0f %% of them are on "
            "textureless patches, where the fill's planes are right more often than the simulator's scenes taught "
            "the calibration" % (100 * lo / n, 100 * lr / max(1, lo), 100 * flat / max(1, lo)))
    if pr:
        sc, si = _class_sums(pr, "coded pair-A/B"), _class_sums(pr, "circular pair 1.5")

        def rmse(c):
            return 1000 * np.sqrt(c.get("depth_sq_err", 0.0) / c["depth_pixels"]) if c.get("depth_pixels") else float("nan")
        sq = sum(c.get("depth_sq_err", 0.0) for c in sc.values()) or 1.0
        part = ["%s %.0f vs %.0f mm (%.0f %% of the coded pair's squared error)" % (
            label.split(" (")[0], rmse(sc[k]), rmse(si.get(k, {})), 100 * sc[k].get("depth_sq_err", 0.0) / sq)
            for k, label in CLASS_NAMES if k in sc]
        why["coded depth RMSE ≤ ½ circular pair's"] = "RMSE pooled by class, coded vs circular: " + "; ".join(part)
    if df:
        pe = _med(df, "psfcam", "pixel_median_err_mm")
        why["diffusion confidence ratio ≥ 2"] = (
            "a pixel is right within 0.05 mm, and a pixel's own error is %.3f mm at the median (the cards' medians "
            "are far closer): right and wrong pixels differ by less than the estimate's scatter, so no per-pixel "
            "score separates them twofold" % pe)
    worst = _worst_card(df) if df else None
    if worst:
        scene, k, err, tex, tex_med, bf_err = worst
        why["diffusion every card within 0.05 mm (worst scene)"] = (
            "%s card %d (%+.3f mm): its high-pass texture is %.4f against a median card's %.4f, and the brute-force "
            "size search misses it too (%+.3f mm): the card carries too little signal" % (scene, k + 1, err, tex,
                                                                                         tex_med, bf_err))
    return why


def tables(results, size, elapsed):
    parts = ["psfcam independent evaluation, %d×%d, %.0f s" % (size, size, elapsed)]
    for title, fn, key in (("Focal sweep", sweep_tables, "sweep"), ("Coded pair DFD", pair_tables, "pair"),
                           ("Depth from diffusion", diffusion_tables, "diffusion")):
        if key in results:
            full, med = fn(results)
            parts += ["", "### " + title, ""] + full + [""] + med
            if key == "sweep" and FOCUS_STACK not in _systems(_rows(results, "sweep")):
                parts += ["", "focus-stack: column absent (FOCUS_STACK not set); `FOCUS_STACK=/path/to/focus-stack "
                          "make eval` adds it (eval/README.md: building it outside the repository)."]
    parts += ["", "### Targets (issue 15 §3) on the default settings", "",
              "| target | measured | held | where the miss comes from |", "|---|---|---|---|"]
    why = miss_causes(results)
    for name, v, ok in targets(results):
        parts.append("| %s | %s | %s | %s |" % (name, v if isinstance(v, str) else _f(v), "yes" if ok else "**no**",
                                               "" if ok else why.get(name, "")))
    misses = miss_lines(results)
    if len(misses) > 2:
        parts += ["", "### Where the defaults miss", "",
                  "Every valid pixel of every scene, pooled, by its class in the truth (`score.pixel_classes`): the "
                  "depth-edge zone, where a window straddles two depths; textureless patches outside it; the rest.", ""]
        parts += misses
    cal = calibration_lines(results)
    if len(cal) > 2:
        parts += ["", "### Confidence calibration", "",
                  "Each method's default confidence is mapped to the probability of being right, fitted on the "
                  "simulator (`eval/calibrate.py`) and never on these scenes. Pooled over every scene's pixels; "
                  "ECE = Σ over ten equal confidence bins of (share of pixels) × |right − mean confidence|.", ""] + cal
        parts += ["", "![reliability diagrams](realdata/calibration.png)"]
    sw = _rows(results, "sweep")
    oracle = [s for s in _systems(sw) if s.startswith("oracle")]
    if oracle:
        parts += ["", "The sweep's in-focus frame is itself blurred by the sweep (the blur crosses ±c during its "
                  "exposure): composing the nearest frame at the true index with the shake undone gives a median "
                  "of %.1f dB, the ceiling for a method that composes frames." % _med(sw, oracle[0], "psnr")]
    return "\n".join(parts)


def machine():
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg()[1]
    return "%s, %d cores, %s %s, load average %.1f over the last 5 min at the end (other work shares the cores)" % (
        cpu, os.cpu_count() or 0, platform.system(), platform.release(), load)


def write_docs(docs, results, text, size, elapsed, argv):
    pic_dir = os.path.join(docs, "realdata")
    os.makedirs(pic_dir, exist_ok=True)
    for f in os.listdir(pic_dir):
        if f.endswith(".png"):
            os.remove(os.path.join(pic_dir, f))
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except OSError:
        rev = "unknown"
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = ["# Independent evaluation on real photographs (`make eval`)", "",
             "Generated by `eval/run_eval.py %s` on %s, commit %s; machine: %s. Total %.0f s. How the scenes are "
             "rendered, what each column means and how the baselines run: `eval/README.md`." % (
                 argv, now, rev, machine(), elapsed), "",
             "Every psfcam row is `psfcam process ...` with its default settings (rows marked [..] are "
             "non-default runs, listed for comparison). Pictures: truth | psfcam | |error| (sweep: in-focus "
             "index, error 0–3 frames; coded pair: blur of A, error 0–3 px; diffusion: depth behind the diffuser, "
             "error 0–0.15 mm); grey = unknown.", "", text.split("\n", 1)[1], ""]
    png = calibration_picture(results)
    if png:
        with open(os.path.join(pic_dir, "calibration.png"), "wb") as f:
            f.write(png)
    for method, title in (("sweep", "Focal sweep"), ("pair", "Coded pair (pair-A/B, default settings)"),
                          ("diffusion", "Depth from diffusion")):
        if method not in results:
            continue
        lines += ["## Pictures: " + title, ""]
        for s in results[method]:
            fn = "%s-%s.png" % (method, s["name"])
            with open(os.path.join(pic_dir, fn), "wb") as f:
                f.write(s["png"])
            lines += ["**%s** — %s (photographs: %s)" % (s["name"], s["description"], ", ".join(s["photos"])), "",
                      "![%s](realdata/%s)" % (s["name"], fn), ""]
    with open(os.path.join(docs, "realdata.md"), "w") as f:
        f.write("\n".join(lines))
