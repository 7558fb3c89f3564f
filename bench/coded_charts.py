#!/usr/bin/env python3
"""Charts of the aperture criteria and searches (thesis figs. 3.2, 3.3, 4.4, 4.5, 4.7, 4.8):
R against sigma for the patterns, the circular and Gaussian pairs' criterion against their size
ratio, M curves, power-spectrum slices of single patterns and of pairs, and the genetic search's
convergence against the randomised linear and random searches at the same budget.

    python3 bench/coded_charts.py build/release/tools/psfcam docs/results/coded [CHART ...]

CHART is any of r_vs_sigma, pair_ratio, gaussian_ratio, m_curves, spectra, pair_spectra,
convergence (default: all). Every number comes from `psfcam --json aperture evaluate` or
`aperture optimize`; points.json keeps them (charts not redrawn keep their old points). The
convergence chart runs nine Table 3.1-sized searches (about a minute and a half on two cores).
"""
import json
import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SIGMAS = [0.0001, 0.001, 0.002, 0.005, 0.008, 0.01, 0.02, 0.03]
PUBLISHED = ["circular", "levin2007", "veeraraghavan2007"]
LABELS = {"circular": "circular", "levin2007": "Levin et al. 2007", "veeraraghavan2007": "Veeraraghavan et al. 2007"}
CHARTS = ["r_vs_sigma", "pair_ratio", "gaussian_ratio", "m_curves", "spectra", "pair_spectra", "convergence"]
# Ratios at which the small disk's first OTF zero meets the large disk's 2nd and 3rd: j1,k / j1,1
# for the zeros of the Bessel function J1 (3.8317, 7.0156, 10.1735).
DISK_ZERO_RATIOS = [7.0156 / 3.8317, 10.1735 / 3.8317]


def run(psfcam, args):
    return json.loads(subprocess.run([psfcam, "--json", "--quiet", *args], check=True, capture_output=True,
                                     text=True).stdout)


def evaluate(psfcam, patterns, sigma, pair=False, noise="same_sigma", extra=()):
    args = ["aperture", "evaluate", *patterns, "--sigma", str(sigma), "--noise-model", noise, *extra]
    if pair:
        args.append("--pair")
    return run(psfcam, args)


def save(fig, out, name):
    fig.tight_layout()
    fig.savefig(out / name, dpi=120)
    plt.close(fig)


def argmax(xs, ys):
    i = max(range(len(ys)), key=lambda k: ys[k])
    return xs[i], ys[i]


def chart_r_vs_sigma(psfcam, out, bank):
    """R(K, sigma) for the published patterns and the bank pattern optimised at each sigma."""
    series = {p: [] for p in PUBLISHED + ["bank"]}
    for s in SIGMAS:
        res = evaluate(psfcam, PUBLISHED + [str(bank / f"sigma-{s:g}.json")], s)["results"]
        for p, r in zip(PUBLISHED, res[:3]):
            series[p].append(r["R"])
        series["bank"].append(res[3]["R"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for p in PUBLISHED + ["bank"]:
        ax.loglog(SIGMAS, series[p], marker="o", label=LABELS.get(p, "optimised for that σ (bank)"))
    ax.set_xlabel("noise σ (image range 0..1)")
    ax.set_ylabel("R (eq 3.15), lower is better")
    ax.set_title("Single-aperture quality against noise, blur 26 px")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    save(fig, out, "r_vs_sigma.png")
    return {"sigma": SIGMAS, **series}


def analytic_disk_pair_r(ratios, sigma=0.005, d_star=15.0, grid=128, prior_scale=1e-3, cs=(0.95, 1.05)):
    """The same criterion (eq 4.8-4.9, shot noise, A = scale/|xi|^2) for ideal disks: OTF = jinc of
    the disk times the pixel's sinc (area sampling), aliases up to +-2 summed, no pattern grid.
    Only the hypotheses next to c = 1 are scored: for circular pairs the CLI's minimum lies there
    at every ratio (checked in chart_pair_ratio)."""
    f = np.fft.fftfreq(grid)
    fx, fy = np.meshgrid(f, f)
    r2 = fx ** 2 + fy ** 2
    nz = r2 > 0
    inv_a = r2[nz] / prior_scale
    # J1(x) = (1/pi) * integral_0^pi cos(tau - x sin tau) dtau, tabulated (midpoint rule, 512 nodes)
    xs = np.linspace(0.0, np.pi * d_star * max(cs) * 3.6, 40001)
    tau = (np.arange(512) + 0.5) * np.pi / 512
    j1 = np.concatenate([np.cos(tau[None, :] - xs[i:i + 4000, None] * np.sin(tau)[None, :]).mean(axis=1)
                         for i in range(0, len(xs), 4000)])

    def otf(diam):
        out = np.zeros_like(r2)
        for kx in range(-2, 3):
            for ky in range(-2, 3):
                x, y = fx + kx, fy + ky
                a = np.pi * diam * np.hypot(x, y)
                jinc = np.where(a > 1e-9, 2 * np.interp(a, xs, j1) / np.maximum(a, 1e-9), 1.0)
                out += jinc * np.sinc(x) * np.sinc(y)
        return out[nz]

    t1 = np.pi / 4  # the large disk's share of the square frame's light
    out = []
    for q in ratios:
        s1, s2 = sigma / np.sqrt(t1), sigma * q / np.sqrt(t1)
        k1s, k2s = otf(d_star), otf(d_star / q)
        m = []
        for c in cs:
            k1, k2 = otf(c * d_star), otf(c * d_star / q)
            d2 = (k1 * k2s - k2 * k1s) ** 2
            terms = d2 / inv_a / (s2 ** 2 * k1 ** 2 + s1 ** 2 * k2 ** 2 + s1 ** 2 * s2 ** 2 * inv_a)
            m.append(sigma * np.sqrt(terms.sum() / grid ** 2))
        out.append(float(min(m)))
    return out


def chart_pair_ratio(psfcam, out, bank):
    """Circular pairs: R = min_c M against the radius ratio (thesis fig 4.5b: 1.5). Shot noise: the
    smaller disk passes less light, so its image is noisier (docs/methods.md §3)."""
    ratios = [round(1.1 + 0.05 * i, 2) for i in range(49)]  # 1.1 ... 3.5
    pairs = [evaluate(psfcam, ["circular", f"circular:{1.0 / q:.5f}"], 0.005, pair=True, noise="shot")["pair"]
             for q in ratios]
    pair_r = [p["R"] for p in pairs]
    argmin_c = [p["c"][min(range(len(p["M"])), key=lambda i: p["M"][i])] for p in pairs]
    if any(abs(c - 1.0) > 0.051 for c in argmin_c):
        print("warning: a circular pair's M is smallest away from c = 1; the analytic curve scores only c = 0.95, 1.05")
    analytic = analytic_disk_pair_r(ratios)

    def maxima(r):
        low = [(q, x) for q, x in zip(ratios, r) if q <= 2.0]
        high = [(q, x) for q, x in zip(ratios, r) if q > 2.0]
        return max(low, key=lambda t: t[1]), max(high, key=lambda t: t[1])

    first, second = maxima(pair_r)
    a_first, a_second = maxima(analytic)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(ratios, pair_r, marker="o", ms=3, label="33-cell circular patterns (CLI)")
    ax.plot(ratios, analytic, color="C1", lw=1, label="ideal disks, analytic OTF (no grid)")
    for k, z in enumerate(DISK_ZERO_RATIOS):
        ax.axvline(z, color="grey", ls=":", lw=1, label="OTF zeros coincide (j₁,ₖ / j₁,₁)" if k == 0 else None)
    ax.axvspan(1.1, 2.0, color="0.9", zorder=0, label="thesis's plotted range")
    for q, r in (first, second):
        ax.annotate(f"{q:g}: {r:.5f}", (q, r), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=8)
    lo, hi = min(pair_r), max(pair_r + analytic)
    ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.1 * (hi - lo))
    ax.set_xlabel("radius ratio of the circular pair")
    ax.set_ylabel("pair criterion R = min M (eq 4.9), higher is better")
    ax.set_title("Circular pairs, shot noise, σ = 0.005, d* = 15 px")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    save(fig, out, "pair_ratio.png")
    return {"ratio": ratios, "R": pair_r, "argmin_c": argmin_c, "R_analytic_disks": analytic, "sigma": 0.005,
            "noise_model": "shot", "pattern_grid": 33, "max_up_to_2": list(first), "max_past_2": list(second),
            "analytic_max_up_to_2": list(a_first), "analytic_max_past_2": list(a_second),
            "zero_coincidence_ratios": DISK_ZERO_RATIOS}


def chart_gaussian_ratio(psfcam, out, bank):
    """Gaussian pairs (thesis §4.3: ~1.7; Rajagopalan & Chaudhuri 1.73): R against the width
    ratio under each noise model. w = 0.3 of the half frame is untruncated to 0.2 % of its light."""
    ratios = [1.1, 1.2, 1.3, 1.4, 1.5, 1.55, 1.6, 1.65, 1.7, 1.75, 1.8, 1.85, 1.9, 1.95, 2.0, 2.1, 2.2, 2.3, 2.4,
              2.5, 2.6, 2.7, 2.8, 3.0]
    curves = [("read", 0.3), ("shot", 0.3), ("same_sigma", 0.3), ("read", 0.5)]
    result = {"ratio": ratios, "sigma": 0.005, "pattern_grid": 33, "curves": {}}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for noise, w in curves:
        r = [evaluate(psfcam, [f"gaussian:{w}", f"gaussian:{w / q:.5f}"], 0.005, pair=True, noise=noise)["pair"]["R"]
             for q in ratios]
        best_q, best_r = argmax(ratios, r)
        label = f"{noise}, w = {w}: best {best_q:g}"
        result["curves"][f"{noise} w={w}"] = {"R": r, "best_ratio": best_q, "best_R": best_r}
        ax.plot(ratios, [x / best_r for x in r], marker="o", ms=3, label=label,
                ls="--" if w != 0.3 else "-")
    ax.axvline(1.73, color="grey", ls=":", lw=1, label="1.73 (Rajagopalan & Chaudhuri)")
    ax.set_xlabel("width ratio of the Gaussian pair")
    ax.set_ylabel("R / its maximum (eq 4.9)")
    ax.set_title("Gaussian pairs by noise model, σ = 0.005, d* = 15 px")
    ax.set_ylim(0.6, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    save(fig, out, "gaussian_ratio.png")
    return result


def chart_m_curves(psfcam, out, bank):
    """M(c) for the ratio-1.5 circular pair and the shipped pair (fig. 4.4/4.8 style)."""
    result = {}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for pats, label in [(["circular", "circular:0.6667"], "circular pair, ratio 1.5"),
                        ([str(bank / "pair-A.json"), str(bank / "pair-B.json")], "shipped pair (config/apertures)")]:
        pair = evaluate(psfcam, pats, 0.005, pair=True, noise="shot")["pair"]
        result[label] = {"c": pair["c"], "M": pair["M"]}
        ax.plot(pair["c"], pair["M"], marker=".", label=label)
    ax.set_xlabel("c (hypothesis blur / true blur)")
    ax.set_ylabel("M (eq 4.8)")
    ax.set_title("How well a pair rejects wrong blur sizes (shot noise, σ = 0.005, d* = 15 px)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, out, "m_curves.png")
    return result


def slices(psfcam, patterns, blur_px, grid=128):
    res = evaluate(psfcam, patterns, 0.005, extra=["--slices", "--blur-px", str(blur_px), "--grid", str(grid)])
    return [r["power_spectrum_slice"] for r in res["results"]]


def slice_summary(s):
    """Smallest |K|^2 on the slice (0 < xi <= 1/2) and the first local minimum's frequency."""
    n = len(s) - 1  # bins 0 .. grid/2
    freqs = [k / (2 * n) for k in range(n + 1)]
    first_dip = next((freqs[k] for k in range(1, n) if s[k] < s[k - 1] and s[k] <= s[k + 1]), None)
    return {"min": min(s[1:]), "first_dip_cycles_per_px": first_dip}


def style_slice_axis(ax, title, top):
    """Axis of a horizontal power-spectrum slice: log scale down to 1e-7, grid and legend."""
    ax.set_xlabel("ξ (cycles/px), horizontal slice")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_ylim(1e-7, top)


def chart_spectra(psfcam, out, bank):
    """Fig 3.3: |K(xi)|^2 along the horizontal frequency axis at the evaluation blur (26 px)."""
    blur = 26
    a = PUBLISHED + [str(bank / "sigma-0.001.json")]
    b_sigmas = [0.0001, 0.001, 0.01]
    sa = slices(psfcam, a, blur)
    sb = slices(psfcam, [str(bank / f"sigma-{s:g}.json") for s in b_sigmas], blur)
    freqs = [k / (2 * (len(sa[0]) - 1)) for k in range(len(sa[0]))]
    result = {"blur_px": blur, "grid": 128, "xi_cycles_per_px": freqs, "a": {}, "b": {}}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for p, s in zip(PUBLISHED + ["bank σ = 0.001"], sa):
        axes[0].semilogy(freqs, s, label=LABELS.get(p, p))
        result["a"][p] = {"slice": s, **slice_summary(s)}
    for sig, s in zip(b_sigmas, sb):
        axes[1].semilogy(freqs, s, label=f"bank σ = {sig:g}")
        result["b"][f"bank σ = {sig:g}"] = {"slice": s, **slice_summary(s)}
    for ax, title in zip(axes, ["(a) references and the pattern optimised for σ = 0.001",
                                "(b) patterns optimised for three noise levels"]):
        style_slice_axis(ax, title, 1.5)
    axes[0].set_ylabel("|K(ξ)|² (unit-sum PSF), blur 26 px")
    save(fig, out, "spectra.png")
    return result


def chart_pair_spectra(psfcam, out, bank):
    """Fig 4.7: the two patterns' |K|^2 slices and their joint spectrum |K1|^2 + |K2|^2 at d*."""
    blur = 15
    pairs = [("circular pair, ratio 1.5", ["circular", "circular:0.6667"], ["large disk", "small disk"]),
             ("shipped coded pair", [str(bank / "pair-A.json"), str(bank / "pair-B.json")], ["A", "B"])]
    result = {"blur_px": blur, "grid": 128}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, (title, pats, names) in zip(axes, pairs):
        s1, s2 = slices(psfcam, pats, blur)
        joint = [x + y for x, y in zip(s1, s2)]
        freqs = [k / (2 * (len(s1) - 1)) for k in range(len(s1))]
        result["xi_cycles_per_px"] = freqs
        result[title] = {names[0]: {"slice": s1, **slice_summary(s1)}, names[1]: {"slice": s2, **slice_summary(s2)},
                         "joint": {"slice": joint, **slice_summary(joint)}}
        ax.semilogy(freqs, s1, ls="--", label=f"|K|² {names[0]}")
        ax.semilogy(freqs, s2, ls="--", label=f"|K|² {names[1]}")
        ax.semilogy(freqs, joint, color="k", lw=1.5, label="joint |K₁|² + |K₂|²")
        style_slice_axis(ax, f"{title}, d* = {blur} px", 3)
    axes[0].set_ylabel("power spectrum")
    save(fig, out, "pair_spectra.png")
    return result


def chart_convergence(psfcam, out, bank):
    """Fig 3.2: best-so-far R against evaluations, Table 3.1 budget (S 4000, M 400, G 80: 288 400
    evaluations), shot noise as the bank, sigma = 0.005, three seeds per search."""
    searches = [("genetic", "genetic (Table 3.1)"), ("random_linear", "randomised linear"), ("random", "random patterns")]
    result = {"sigma": 0.005, "noise_model": "shot", "seeds": [1, 2, 3], "runs": {}}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colours = {"genetic": "C3", "random_linear": "C0", "random": "C7"}
    for method, label in searches:
        result["runs"][method] = []
        for seed in result["seeds"]:
            r = run(psfcam, ["aperture", "optimize", "--sigma", "0.005", "--seed", str(seed), "--set", "noise_model=shot",
                             "--set", f"search={method}"])
            result["runs"][method].append({"seed": seed, "evaluations": r["curve_evaluations"], "R": r["curve"],
                                           "final_R": r["R"], "open_fraction": r["open_fraction"],
                                           "seconds": r["seconds"]})
            ax.plot(r["curve_evaluations"], r["curve"], color=colours[method], lw=1,
                    label=label if seed == 1 else None)
        result["R_circular"] = r["R_circular"]
    ax.axhline(result["R_circular"], color="k", ls=":", lw=1, label="circular aperture")
    ax.set_xlabel("evaluations of R")
    ax.set_ylabel("best R so far (eq 3.15), lower is better")
    ax.set_title("Search convergence, 13×13 binary, σ = 0.005, shot noise (3 seeds each)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, out, "convergence.png")
    return result


def main():
    psfcam, out = sys.argv[1], Path(sys.argv[2])
    wanted = sys.argv[3:] or CHARTS
    unknown = [c for c in wanted if c not in CHARTS]
    if unknown:
        sys.exit(f"unknown chart(s) {unknown}; expected any of {CHARTS}")
    bank = Path(__file__).resolve().parent.parent / "config" / "apertures"
    out.mkdir(parents=True, exist_ok=True)
    points_path = out / "points.json"
    points = json.loads(points_path.read_text()) if points_path.exists() else {}
    points.pop("m_curve", None)  # the earlier name of m_curves
    for name in wanted:
        points[name] = globals()[f"chart_{name}"](psfcam, out, bank)
        print(f"{name}.png written", flush=True)
    points_path.write_text(json.dumps(points, indent=1) + "\n")
    print(f"points.json written to {out}")


if __name__ == "__main__":
    main()
