#!/usr/bin/env python3
"""Charts of the aperture criteria (thesis figs. 3.x and 4.4): R against sigma for the patterns,
the circular pair's criterion against its radius ratio, and the pair's M curve.

    python3 bench/coded_charts.py build/release/tools/psfcam docs/results/coded

Every number comes from `psfcam --json aperture evaluate`; points.json keeps them.
"""
import json
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SIGMAS = [0.0001, 0.001, 0.002, 0.005, 0.008, 0.01, 0.02, 0.03]
PUBLISHED = ["circular", "levin2007", "veeraraghavan2007"]


def evaluate(psfcam, patterns, sigma, pair=False, noise="same_sigma"):
    cmd = [psfcam, "--json", "aperture", "evaluate", *patterns, "--sigma", str(sigma), "--noise-model", noise]
    if pair:
        cmd.append("--pair")
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)


def main():
    psfcam, out = sys.argv[1], Path(sys.argv[2])
    root = Path(__file__).resolve().parent.parent
    bank = root / "config" / "apertures"
    out.mkdir(parents=True, exist_ok=True)
    points = {"r_vs_sigma": {}, "pair_ratio": {}, "m_curve": {}}

    # 1. R(K, sigma) for the published patterns and the bank pattern optimised at each sigma.
    series = {p: [] for p in PUBLISHED + ["bank"]}
    own = []  # the bank pattern optimised for sigma, scored at sigma
    for s in SIGMAS:
        pats = PUBLISHED + [str(bank / f"sigma-{s:g}.json")]
        res = evaluate(psfcam, pats, s)["results"]
        for p, r in zip(PUBLISHED, res[:3]):
            series[p].append(r["R"])
        own.append(res[3]["R"])
    series["bank"] = own
    points["r_vs_sigma"] = {"sigma": SIGMAS, **series}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for p, label in [("circular", "circular"), ("levin2007", "Levin et al. 2007"),
                     ("veeraraghavan2007", "Veeraraghavan et al. 2007"), ("bank", "optimised for that σ (bank)")]:
        ax.loglog(SIGMAS, series[p], marker="o", label=label)
    ax.set_xlabel("noise σ (image range 0..1)")
    ax.set_ylabel("R (eq 3.15), lower is better")
    ax.set_title("Single-aperture quality against noise, blur 26 px")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "r_vs_sigma.png", dpi=120)
    plt.close(fig)

    # 2. Circular pairs: pair criterion R = min_c M against the radius ratio (the thesis finds ~1.5).
    # Shot noise: the smaller disk passes less light, so its image is noisier (METHODS.md).
    ratios = [1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 2.0, 2.2, 2.5, 3.0]
    pair_r = []
    for q in ratios:
        pair_r.append(evaluate(psfcam, ["circular", f"circular:{1.0 / q:.4f}"], 0.005, pair=True, noise="shot")["pair"]["R"])
    points["pair_ratio"] = {"ratio": ratios, "R": pair_r, "sigma": 0.005, "noise_model": "shot"}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(ratios, pair_r, marker="o")
    best = ratios[max(range(len(ratios)), key=lambda i: pair_r[i])]
    ax.axvline(best, color="grey", ls="--", lw=1)
    ax.set_xlabel("radius ratio of the circular pair")
    ax.set_ylabel("pair criterion R = min M (eq 4.9), higher is better")
    ax.set_title(f"Circular pairs, shot noise, σ = 0.005: best ratio {best}")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "pair_ratio.png", dpi=120)
    plt.close(fig)

    # 3. M(c) for the ratio-1.5 circular pair and the shipped pair (fig. 4.4/4.8 style).
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for pats, label in [(["circular", "circular:0.6667"], "circular pair, ratio 1.5"),
                        ([str(bank / "pair-A.json"), str(bank / "pair-B.json")], "shipped pair (config/apertures)")]:
        pair = evaluate(psfcam, pats, 0.005, pair=True, noise="shot")["pair"]
        points["m_curve"][label] = {"c": pair["c"], "M": pair["M"]}
        ax.plot(pair["c"], pair["M"], marker=".", label=label)
    ax.set_xlabel("c (hypothesis blur / true blur)")
    ax.set_ylabel("M (eq 4.8)")
    ax.set_title("How well a pair rejects wrong blur sizes (shot noise, σ = 0.005, d* = 15 px)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "m_curves.png", dpi=120)
    plt.close(fig)

    (out / "points.json").write_text(json.dumps(points, indent=1) + "\n")
    print(f"charts and points.json written to {out}; best circular ratio {best}")


if __name__ == "__main__":
    main()
