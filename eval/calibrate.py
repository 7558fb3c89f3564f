#!/usr/bin/python3
"""Fit the confidence calibration of every mode on the simulator (`make calibrate`).

For each mode, `psfcam simulate` renders a set of scenes with several textures, shakes and seeds;
`psfcam process` runs on each with its default settings but calibrate_confidence=false (the raw
score). Every pixel gives (raw score, right?) against the simulator's truth: sweep index within ±1
frame, coded-pair blur within ±1 px, diffusion depth within ±0.05 mm. "right" against the raw score
is fitted by isotonic regression (pool adjacent violators) over 21 bins centred on the knots 0,
0.05, …, 1 (with a 1 % ramp under it, so that the map is strictly increasing), and the knots go into pipeline/src/common/confidence_calibration.cpp (--write). The
calibration is checked on the independent suite by `make eval` (eval/README.md, "Calibration").

The fit never sees the evaluation suite's scenes, renderer or photographs.
"""

import argparse
import json
import multiprocessing
import os
import re
import subprocess
import sys
import time

import numpy as np
import tifffile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import score  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TABLE_FILE = os.path.join(ROOT, "pipeline", "src", "common", "confidence_calibration.cpp")
KNOTS = 21
RAMP = 0.01

TEXTURES = ("strong", "weak", "pink")
# Photographs as textures, from the Debian packages this script already needs (scipy's bundled
# raccoon face and ascent, matplotlib's Grace Hopper): natural images have smooth patches, edges
# and a wide spread of local contrast, which the synthetic textures do not. None of them is one of
# the evaluation suite's photographs (scikit-image's, eval/README.md). Written to the work folder
# as 16-bit grey TIFFs (values 0..1 of the 8-bit originals) and named "photo:NAME" below.
PHOTOS = ("face", "ascent", "hopper")
# (mode, scene, extra simulate settings): the training set. Scenes and textures are the simulator's
# own; shake and seeds vary the difficulty.
# Low-contrast variants span the breakdown maps' range (docs/results/breakdown/), where a method
# leaves its regime, so that the fit has seen it.
LOW_CONTRAST = (0.1, 0.03, 0.01, 0.003)
BANK = os.path.join(ROOT, "config", "apertures")
PAIR = {"aperture_a": os.path.join(BANK, "pair-A.json"), "aperture_b": os.path.join(BANK, "pair-B.json"),
        "near_m": 0.8, "far_m": 0.92}
TRAIN = {
    "sweep": [(s, {"texture": t, "shake_px": sh, "seed": 11 + i})
              for i, (s, t, sh) in enumerate((s, t, sh) for s in ("staircase", "tilted_plane", "balls", "wall", "highlights")
                                               for t in TEXTURES for sh in (0.0, 0.7))] +
             [(s, {"texture": "strong", "contrast": c, "seed": 41 + i})
              for i, (s, c) in enumerate((s, c) for s in ("staircase", "tilted_plane", "balls") for c in LOW_CONTRAST)],
    # The coded-pair mode's own pair, the bank's pair-A/B (config/apertures/index.json), focused in
    # the middle of 0.8–0.92 m (1/z, the simulator's default for a non-circular pair): blur
    # −11…+11 px, both sides of the focal plane, as a user focuses it. No fronto-parallel plane: its
    # blur range (the truth's, 1 px wider) holds only 3–4 px, so every estimate in it is right
    # whatever the raw score, which teaches the fit that a zero margin is right. The wall is
    # untextured whatever the texture setting, so it runs once. The photographs (PHOTOS) are laid
    # on the same scenes at full contrast and on the tilted plane at 0.3.
    "coded_pair": [(s, dict(PAIR, texture=t, seed=31 + i))
                   for i, (s, t) in enumerate((s, t) for s in ("staircase", "tilted_plane", "highlights")
                                              for t in TEXTURES)] +
                  [("wall", dict(PAIR, seed=45))] +
                  [(s, dict(PAIR, texture="photo:" + t, seed=81 + i))
                   for i, (s, t) in enumerate((s, t) for s in ("staircase", "tilted_plane", "highlights")
                                              for t in PHOTOS)] +
                  [("tilted_plane", dict(PAIR, texture="photo:" + t, contrast=0.3, seed=91 + i))
                   for i, t in enumerate(PHOTOS)] +
                  [(s, dict(PAIR, texture="strong", contrast=c, seed=61 + i))
                   for i, (s, c) in enumerate((s, c) for s in ("staircase", "tilted_plane") for c in LOW_CONTRAST[:2])],
    # Cards with each texture; the relief's texture is fixed by the simulator (the texture setting
    # does not change it), so it runs with two seeds only.
    "diffusion_pair": [("cards", {"texture": t, "seed": 51 + i})
                       for i, t in enumerate(t for t in TEXTURES for _ in (0, 1))] +
                      [("relief", {"seed": 57 + i}) for i in (0, 1)] +
                      [("cards", {"texture": "strong", "contrast": c, "seed": 71 + i})
                       for i, c in enumerate(LOW_CONTRAST[:2])],
}
MIN_FIT_PIXELS = 20000  # a regime with fewer pixels in the fit gets no table of its own
PROCESS = {"sweep": "sweep", "coded_pair": "coded-pair", "diffusion_pair": "diffusion-pair"}
TOLERANCE = {"sweep": ("index.tif", "index.tif", 1.0), "coded_pair": ("blur.tif", "blur.tif", 1.0),
             "diffusion_pair": ("depth.tif", "depth.tif", 0.05)}
SIZE = {"sweep": (512, 384), "coded_pair": (512, 384), "diffusion_pair": (512, 384)}


def read(path):
    """A float image; of a multi-page file (the coded pair's truth: A's blur, then B's) the first page."""
    if not os.path.exists(path):
        return None
    a = tifffile.imread(path).astype(np.float64)
    return a[0] if a.ndim == 3 else a


def photo_path(work, name):
    return os.path.join(work, "textures", name + ".tif")


def write_photos(work):
    """The PHOTOS as 16-bit grey TIFFs in work/textures/."""
    import warnings
    import matplotlib
    import matplotlib.image
    with warnings.catch_warnings():  # scipy.misc's images are deprecated in favour of a download
        warnings.simplefilter("ignore", DeprecationWarning)
        import scipy.misc
        images = {"face": scipy.misc.face(gray=True), "ascent": scipy.misc.ascent()}
    hopper = matplotlib.image.imread(os.path.join(matplotlib.get_data_path(), "sample_data", "grace_hopper.jpg"))
    images["hopper"] = hopper.astype(np.float64).mean(axis=2)
    os.makedirs(os.path.join(work, "textures"), exist_ok=True)
    for name in PHOTOS:
        grey = np.clip(np.asarray(images[name], dtype=np.float64) / 255.0, 0.0, 1.0)
        tifffile.imwrite(photo_path(work, name), np.round(grey * 65535).astype(np.uint16))


def run_one(job):
    """Simulate one scene and process it with the raw score; returns (raw, right) of its valid pixels."""
    psfcam, work, mode, k, scene, settings = job
    d = os.path.join(work, mode, "%02d-%s" % (k, scene))
    w, h = SIZE[mode]
    sets = dict(settings, width=w, height=h)
    if sets.get("texture", "").startswith("photo:"):
        sets["texture"] = photo_path(work, sets["texture"][len("photo:"):])
    args = [psfcam, "-q", "simulate", scene, "--mode", mode, "--out", d]
    for key, v in sets.items():
        args += ["--set", "%s=%s" % (key, json.dumps(v) if not isinstance(v, str) else v)]
    subprocess.run(["rm", "-rf", d], check=True)
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        return mode, scene, None, r.stderr.strip()
    out = os.path.join(d, "out")
    extra = []
    if mode == "coded_pair":  # the scene's blur range, as a user gives it: the truth's, 1 px wider
        blur = read(os.path.join(d, "truth", "blur.tif"))
        extra = ["--blur-range", "%.1f:%.1f" % (np.floor(np.nanmin(blur)) - 1, np.ceil(np.nanmax(blur)) + 1)]
    # diffusion: the default search (no --depth-range), the one the table is applied on by default
    r = subprocess.run([psfcam, "-q", "process", PROCESS[mode], "--input", d, "--out", out,
                        "--set", "calibrate_confidence=false"] + extra, capture_output=True, text=True)
    if r.returncode != 0:
        return mode, scene, None, r.stderr.strip()
    est_name, truth_name, tol = TOLERANCE[mode]
    est, truth = read(os.path.join(out, est_name)), read(os.path.join(d, "truth", truth_name))
    conf = read(os.path.join(out, "confidence.tif"))
    if est is None or truth is None or conf is None or est.shape != truth.shape:
        return mode, scene, None, "missing or mismatched outputs"
    with open(os.path.join(out, "report.json")) as f:
        regime = json.load(f).get("regime", {}).get("measured", {}).get("calibration", "in_range")
    e, t, c = score.inner(est), score.inner(truth), score.inner(conf)
    valid = np.isfinite(e) & np.isfinite(t) & np.isfinite(c)
    right = np.abs(e - t) <= tol
    return mode, scene, (c[valid].astype(np.float32), right[valid], regime), ""


def isotonic(y, w):
    """Pool adjacent violators: the non-decreasing fit of y with weights w."""
    blocks = []  # [value, weight, count]
    for v, wt in zip(y, w):
        blocks.append([v, wt, 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            v2, w2, n2 = blocks.pop()
            v1, w1, n1 = blocks.pop()
            wsum = w1 + w2
            blocks.append([(v1 * w1 + v2 * w2) / wsum if wsum > 0 else (v1 + v2) / 2, wsum, n1 + n2])
    out = []
    for v, _, n in blocks:
        out += [v] * n
    return np.array(out)


def fit_knots(raw, right):
    """P(right) at the knots: per-bin accuracy (bins centred on the knots), made monotone."""
    b = np.clip(np.rint(np.clip(raw, 0, 1) * (KNOTS - 1)).astype(int), 0, KNOTS - 1)
    n = np.bincount(b, minlength=KNOTS).astype(float)
    hits = np.bincount(b, weights=right.astype(float), minlength=KNOTS)
    have = n > 0
    acc = np.where(have, hits / np.maximum(n, 1), 0.0)
    xs = np.arange(KNOTS)
    # empty bins: linear between their filled neighbours (constant beyond them) before the fit
    acc = np.interp(xs, xs[have], acc[have])
    fit = np.clip(isotonic(acc, np.maximum(n, 1e-3)), 0.0, 1.0)
    # A 1 % ramp under the fit keeps the map strictly increasing, so the calibrated map orders the
    # pixels as the raw score does where pooling made the fit flat.
    return (1.0 - RAMP) * fit + RAMP * xs / (KNOTS - 1)


def apply_knots(knots, raw):
    return np.interp(np.clip(raw, 0, 1), np.linspace(0, 1, KNOTS), knots)


def ece(conf, right):
    """Expected calibration error of pixels (score.py's, over its ten equal bins)."""
    return score.ece(score.calibration_bins(conf, right, np.ones(conf.shape, bool)))


def reliability(conf, right):
    """Per bin: (mean confidence, accuracy, count) — the reliability diagram's points."""
    return [(s_conf / n, s_right / n, int(n))
            for n, s_conf, s_right in score.calibration_bins(conf, right, np.ones(conf.shape, bool)) if n > 0]


def write_tables(fits):
    """Rewrite the tables between the markers of confidence_calibration.cpp."""
    with open(TABLE_FILE) as f:
        text = f.read()
    lines = ["// BEGIN CALIBRATION TABLES (eval/calibrate.py)", "// clang-format off",
             "const ConfidenceCalibration kTables[] = {"]
    for key in sorted(fits):
        fit = fits[key]
        v = ["%.4ff" % x for x in fit["knots"]]
        suite = fit.get("suite", {})
        lines += ['    {"%s", "%s",' % (fit["mode"], fit["regime"]),
                  "     {" + ", ".join(v[:11]) + ",",
                  "      " + ", ".join(v[11:]) + "},",
                  '     "%s", %d, %.4f, %.4f, %.4f, %.4f, %.4f},' % (
                      fit["fitted_on"], fit["pixels"], fit["ece_raw"], fit["ece"], suite.get("ece", -1.0),
                      suite.get("share_at_least_half", -1.0), suite.get("right_at_least_half", -1.0))]
    lines += ["};", "// clang-format on", "// END CALIBRATION TABLES"]
    new = re.sub(r"// BEGIN CALIBRATION TABLES.*?// END CALIBRATION TABLES", "\n".join(lines), text, flags=re.S)
    with open(TABLE_FILE, "w") as f:
        f.write(new)


# The default system of each mode in `make eval`'s results (eval/report.py CALIBRATED).
SUITE_SYSTEM = {"sweep": ("sweep", "psfcam"), "coded_pair": ("pair", "coded pair-A/B"),
                "diffusion_pair": ("diffusion", "psfcam")}


def suite_figures(results_path):
    """Per mode, the calibration checked on the independent suite: ECE and the split at 0.5 of
    every scene's pixels pooled (make eval's results.json)."""
    with open(results_path) as f:
        results = json.load(f)
    out = {}
    for mode, (key, system) in SUITE_SYSTEM.items():
        rows = [r for s in results.get(key, []) for r in s["rows"] if r["system"] == system and r.get("ok")]
        b = score.pool_bins(rows)
        n = b[:, 0].sum()
        if n == 0:
            continue
        hi = b[score.CALIBRATION_BINS // 2:]
        out[mode] = {"ece": score.ece(b), "share_at_least_half": float(hi[:, 0].sum() / n),
                     "right_at_least_half": float(hi[:, 2].sum() / max(1.0, hi[:, 0].sum()))}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--psfcam", default=os.path.join(ROOT, "build", "default", "tools", "psfcam"))
    ap.add_argument("--work", default=os.path.join(ROOT, "build", "calibrate"))
    ap.add_argument("--modes", default="sweep,coded_pair,diffusion_pair")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--write", action="store_true", help="rewrite the tables in " + os.path.relpath(TABLE_FILE, ROOT))
    ap.add_argument("--json", default="", help="also write the fit (knots, reliability) to this file")
    ap.add_argument("--from-json", default="", help="take the fit from this file (--json's) instead of fitting")
    ap.add_argument("--suite", default="", help="make eval's results.json: record the suite's check in the tables")
    a = ap.parse_args()
    if a.from_json:
        with open(a.from_json) as f:
            fits = json.load(f)
        if a.suite:
            checked = suite_figures(a.suite)
            for fit in fits.values():
                # The suite checks the default path, the in-range table's; the others keep -1.
                if fit["regime"] == "in_range" and fit["mode"] in checked:
                    fit["suite"] = checked[fit["mode"]]
        if a.json:
            with open(a.json, "w") as f:
                json.dump(fits, f, indent=1)
        write_tables(fits)
        print("calibrate: wrote " + os.path.relpath(TABLE_FILE, ROOT))
        return
    modes = [m for m in a.modes.split(",") if m]
    jobs = [(a.psfcam, a.work, m, k, s, st) for m in modes for k, (s, st) in enumerate(TRAIN[m])]
    write_photos(a.work)
    t0 = time.time()
    data = {m: [] for m in modes}
    with multiprocessing.Pool(a.jobs) as pool:
        for i, (mode, scene, pixels, err) in enumerate(pool.imap_unordered(run_one, jobs)):
            if pixels is None:
                print("calibrate: %s %s failed: %s" % (mode, scene, err), file=sys.stderr)
                sys.exit(1)
            data[mode].append(pixels)
            print("\r[%d/%d] %s %s" % (i + 1, len(jobs), mode, scene), end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    fits = {}
    for mode in modes:
        for regime in ("in_range", "sparse", "out_of_range"):
            runs = [p for p in data[mode] if p[2] == regime]
            if not runs:
                continue
            raw = np.concatenate([p[0] for p in runs])
            right = np.concatenate([p[1] for p in runs])
            if raw.size < MIN_FIT_PIXELS:
                print("%-15s %-12s %9d px: too few for a table of its own" % (mode, regime, raw.size))
                continue
            knots = fit_knots(raw, right)
            cal = apply_knots(knots, raw)
            key = mode + "/" + regime
            fits[key] = {"mode": mode, "regime": regime, "knots": [float(x) for x in knots], "pixels": int(raw.size),
                         "fitted_on": "simulator: %d runs" % len(runs), "accuracy": float(right.mean()),
                         "ece_raw": ece(raw, right), "ece": ece(cal, right),
                         "reliability_raw": reliability(raw, right), "reliability": reliability(cal, right)}
            f = fits[key]
            print("%-28s %9d px  right %.3f  ECE raw %.3f -> calibrated %.3f  knots %s" % (
                key, f["pixels"], f["accuracy"], f["ece_raw"], f["ece"], " ".join("%.2f" % x for x in knots)))
    print("calibrate: %.0f s" % (time.time() - t0))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(fits, fh, indent=1)
    if a.write:
        if set(modes) != set(TRAIN) or any(m + "/in_range" not in fits for m in TRAIN):
            sys.exit("calibrate: --write needs every mode, each with an in_range fit (--modes %s)" % ",".join(TRAIN))
        write_tables(fits)
        print("calibrate: wrote " + os.path.relpath(TABLE_FILE, ROOT))


if __name__ == "__main__":
    main()
