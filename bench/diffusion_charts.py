#!/usr/bin/env python3
"""Depth from diffusion against depth from defocus on the simulated relief (thesis §5.5.3), and
the five stacked cards (§5.5.2): depth maps against the simulator's truth, error maps and a
profile, as PNG charts with the figures in points.json.

    /usr/bin/python3 bench/diffusion_charts.py build/release/tools/psfcam docs/results/diffusion

Everything comes from `psfcam simulate` and `psfcam process`; the work folder is a temporary one.
Needs numpy, matplotlib and Pillow (Debian's python3-matplotlib, python3-pil).
"""
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib
import numpy as np
from PIL import Image

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
G5 = ROOT / "sim" / "rigs" / "sim-g5-diffusion.json"
SIZE = ["--set", "width=320", "--set", "height=256"]
BORDER = 32  # as in tests/unit/diffusion/accuracy_test.cpp: widest kernel plus the window


def run(*cmd):
    subprocess.run([str(c) for c in cmd], check=True, capture_output=True, text=True)


def tif(path):
    return np.array(Image.open(path), dtype=np.float64)


# the aberrated lens of tests/unit/diffusion/accuracy_test.cpp: a 6 px flare at 30° on a 1 px core
ABERRATION = {"coma_px": 6.0, "coma_angle_deg": 30.0, "blur_px": 1.0}


def rig_with(diffuser, work, name, aberration=None):
    rig = json.loads(G5.read_text())
    rig["diffuser"] = {**diffuser, "distance_mm": 300.0}
    if aberration:
        rig["optics"]["aberration"] = aberration
    path = work / f"{name}.json"
    path.write_text(json.dumps(rig))
    return path


def score(truth, est):
    t = truth[BORDER:-BORDER, BORDER:-BORDER]
    e = est[BORDER:-BORDER, BORDER:-BORDER]
    ok = np.isfinite(e)
    err = e[ok] - t[ok]
    return {"rmse_mm": float(np.sqrt(np.mean(err ** 2))), "median_abs_mm": float(np.median(np.abs(err))),
            "bias_mm": float(np.mean(err)), "valid_fraction": float(ok.mean())}


def relief_run(psfcam, work, name, rig, mode, process, search):
    """Simulate the relief in `mode` and run `psfcam process PROCESS` on it; the truth, the depth
    map as written and the report."""
    d = work / name
    run(psfcam, "simulate", "relief", "--mode", mode, "--rig", rig, *SIZE, "--set", "seed=5", "--out", d)
    run(psfcam, "--json", "process", process, "--input", d, "--rig", rig, *search, "--out", d / "out")
    report = json.loads((d / "out" / "report.json").read_text())
    return tif(d / "truth" / "depth.tif"), tif(d / "out" / "depth.tif"), report


def dfdiff(psfcam, work, name, rig):
    return relief_run(psfcam, work, name, rig, "diffusion_pair", "diffusion-pair", ["--depth-range", "0.5:5.5"])


def dfd(psfcam, work, name, rig):
    truth, depth_m, report = relief_run(psfcam, work, name, rig, "coded_pair", "coded-pair", ["--blur-range", "0:4.5"])
    # depth.tif is metres from the lens; the truth is mm behind the diffuser 300 mm away
    return truth, depth_m * 1000.0 - 300.0, report


def relief_chart(out, truth, maps, points):
    names = list(maps)
    fig, axes = plt.subplots(2, len(names) + 1, figsize=(2.9 * (len(names) + 1), 5.2))
    lo, hi = float(np.nanmin(truth)), float(np.nanmax(truth))
    im = axes[0, 0].imshow(truth, vmin=lo, vmax=hi, cmap="viridis")
    axes[0, 0].set_title("truth\n(mm behind the diffuser)", fontsize=8)
    for i, n in enumerate(names, start=1):
        axes[0, i].imshow(maps[n], vmin=lo, vmax=hi, cmap="viridis")
        axes[0, i].set_title(f"{n.replace(', ', chr(10), 1)}\nRMSE {points[n]['rmse_mm']:.2f} mm", fontsize=8)
        err = axes[1, i].imshow(maps[n] - truth, vmin=-1.0, vmax=1.0, cmap="RdBu_r")
    fig.colorbar(im, ax=axes[0, :].tolist(), shrink=0.8, label="mm")
    fig.colorbar(err, ax=axes[1, 1:].tolist(), shrink=0.8, label="error (mm)")
    row = truth.shape[0] // 2
    axes[1, 0].plot(truth[row], "k", lw=2, label="truth")
    for n in names:
        axes[1, 0].plot(maps[n][row], lw=1, label=n)
    axes[1, 0].set_title(f"row {row}")
    axes[1, 0].set_xlabel("x (px)")
    axes[1, 0].set_ylabel("mm")
    axes[1, 0].legend(fontsize=6)
    for ax in axes.flat[1:]:
        if ax is not axes[1, 0]:
            ax.set_xticks([])
            ax.set_yticks([])
    for ax in axes[0, :]:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("4 mm relief, 28.8 mm f/4.5, 2.3 µm pixels, 300 mm (thesis §5.5.3, simulated)")
    fig.savefig(out / "relief.png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def cards_chart(psfcam, work, out, points):
    rig = json.loads((ROOT / "config" / "rigs" / "sim-lcos.json").read_text())
    rig["optics"]["f_number"] = 1.8
    rig["diffuser"] = {"profile": "gaussian", "angle_deg": 20.0, "distance_mm": 500.0}
    rp = work / "cards.json"
    rp.write_text(json.dumps(rig))
    d = work / "cards"
    run(psfcam, "simulate", "cards", "--mode", "diffusion_pair", "--rig", rp, "--set", "width=256", "--set",
        "height=192", "--set", "seed=4", "--out", d)
    run(psfcam, "--json", "process", "diffusion-pair", "--input", d, "--rig", rp, "--depth-range", "0.5:3",
        "--set", "window_radius_px=8", "--out", d / "out")
    truth, est = tif(d / "truth" / "depth.tif"), tif(d / "out" / "depth.tif")
    levels = sorted(float(v) for v in np.unique(truth))
    medians = []
    for lv in levels:
        m = truth == lv
        for _ in range(10):  # keep pixels 10 px inside their card, as the test does
            m = m & np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1)
        v = est[m & np.isfinite(est)]
        medians.append(float(np.median(v)) if v.size > 50 else float("nan"))
    points["cards"] = {"truth_mm": levels, "median_mm": medians}
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    lo, hi = levels[0] - 0.3, levels[-1] + 0.3
    axes[0].imshow(truth, vmin=lo, vmax=hi, cmap="viridis")
    axes[0].set_title("truth")
    im = axes[1].imshow(est, vmin=lo, vmax=hi, cmap="viridis")
    axes[1].set_title("depth from diffusion")
    fig.colorbar(im, ax=axes[:2].tolist(), shrink=0.8, label="mm behind the diffuser")
    for ax in axes[:2]:
        ax.set_xticks([])
        ax.set_yticks([])
    axes[2].plot(levels, levels, "k--", lw=1, label="truth")
    axes[2].plot(levels, medians, "o", label="median per card")
    axes[2].set_xlabel("true depth (mm)")
    axes[2].set_ylabel("estimated (mm)")
    axes[2].legend()
    axes[2].grid(alpha=0.3)
    fig.suptitle("five cards 0.29 mm apart, 50 mm f/1.8, 20° Gaussian (θ = std) at 500 mm (thesis §5.5.2)")
    fig.savefig(out / "cards.png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def main():
    psfcam, out = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    points = {}
    with tempfile.TemporaryDirectory(prefix="psfcam-diffusion-charts-") as tmp:
        work = Path(tmp)
        maps = {}
        truth = None
        rated = {"profile": "gaussian", "fwhm_deg": 5.0}
        for name, diffuser, aberration in [
                ("DFDiff, Gaussian FWHM 5°", rated, None),
                ("DFDiff, pillbox 5°", {"profile": "pillbox", "angle_deg": 5.0}, None),
                ("DFDiff, Gaussian std 5°", {"profile": "gaussian", "angle_deg": 5.0}, None),
                ("DFDiff, FWHM 5°, aberrated lens", rated, ABERRATION)]:
            key = f"dfdiff{len(maps)}"
            truth, est, report = dfdiff(psfcam, work, key, rig_with(diffuser, work, key, aberration))
            maps[name] = est
            points[name] = {**score(truth, est), "seconds": report["total_ms"] / 1e3,
                            "median_confidence": report["quality"]["confidence"]["median"]}
        for name, aberration in [("DFD, circular pair 1.5", None), ("DFD, pair 1.5, aberrated lens", ABERRATION)]:
            key = f"dfd{len(maps)}"
            t2, est, report = dfd(psfcam, work, key, rig_with(rated, work, key, aberration))
            maps[name] = est
            points[name] = {**score(t2, est), "seconds": report.get("seconds")}
        relief_chart(out, truth, maps, points)
        cards_chart(psfcam, work, out, points)
    (out / "points.json").write_text(json.dumps(points, indent=1) + "\n")
    for k, v in points.items():
        print(k, json.dumps(v))


if __name__ == "__main__":
    main()
