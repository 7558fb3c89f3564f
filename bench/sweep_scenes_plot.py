#!/usr/bin/env python3
"""Charts of bench/sweep_scenes output: the share of pixels within ±1 frame per scene and method
(top), and the all-in-focus PSNR beside the oracle composite's (bottom).

usage: sweep_scenes_plot.py SCENES.json OUT.png   (needs matplotlib: Debian's /usr/bin/python3)
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def bars(ax, rows, scenes, methods, key, fmt):
    width = 0.8 / len(methods)
    for k, m in enumerate(methods):
        xs, vals = [], []
        for i, s in enumerate(scenes):
            r = next((r for r in rows if r["scene"] == s and r["method"] == m and key in r), None)
            if r is None:
                continue
            xs.append(i + (k - (len(methods) - 1) / 2) * width)
            vals.append(r[key])
        drawn = ax.bar(xs, vals, width, label=m)
        for b, v in zip(drawn, vals):
            ax.annotate(fmt.format(v), (b.get_x() + b.get_width() / 2, v), ha="center", va="bottom", fontsize=6)
    ax.set_xticks(range(len(scenes)))
    ax.set_xticklabels([s.replace(", ", ",\n", 1) for s in scenes], fontsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))


def target(ax, value, label, top, ylabel):
    """A dashed target line with its label, the axis range and label."""
    ax.axhline(value, color="grey", lw=0.8, ls="--")
    ax.text(-0.45, value + 0.02 * top, label, ha="left", fontsize=7, color="grey",
            bbox=dict(facecolor="white", edgecolor="none", pad=1))
    ax.set_ylim(0, top)
    ax.set_ylabel(ylabel)


def main():
    rows = json.load(open(sys.argv[1]))
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    scored = [m for m in methods if any(r["method"] == m and "within1_all" in r for r in rows)]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(11, 7.6))
    bars(top, rows, scenes, scored, "within1_all", "{:.2f}")
    target(top, 0.90, "target, all pixels", 1.1, "share of pixels within ±1 frame")
    top.set_title("Focal sweep on the simulator's scenes (256×192, sim-voicecoil)")
    psnr = [m for m in methods if m == "dog" or "defaults" in m or "oracle" in m]
    bars(bottom, rows, scenes, psnr, "psnr_db", "{:.1f}")
    target(bottom, 38.0, "target 38 dB", 50, "all-in-focus PSNR (dB) against the sharp texture")
    fig.tight_layout()
    fig.savefig(sys.argv[2], dpi=110)


if __name__ == "__main__":
    main()
