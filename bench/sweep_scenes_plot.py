#!/usr/bin/env python3
"""Bar chart of bench/sweep_scenes output: the share of pixels within ±1 frame per scene and method.

usage: sweep_scenes_plot.py SCENES.json OUT.png   (needs matplotlib: Debian's /usr/bin/python3)
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    rows = json.load(open(sys.argv[1]))
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(10.5, 4.2))
    for k, m in enumerate(methods):
        vals = [next(r["within1_all"] for r in rows if r["scene"] == s and r["method"] == m) for s in scenes]
        xs = [i + (k - (len(methods) - 1) / 2) * width for i in range(len(scenes))]
        bars = ax.bar(xs, vals, width, label=m)
        for b, v in zip(bars, vals):
            ax.annotate(f"{v:.2f}", (b.get_x() + b.get_width() / 2, v), ha="center", va="bottom", fontsize=7)
    ax.axhline(0.90, color="grey", lw=0.8, ls="--")
    ax.text(-0.45, 0.915, "target, all pixels", ha="left", fontsize=7, color="grey",
            bbox=dict(facecolor="white", edgecolor="none", pad=1))
    ax.set_xticks(range(len(scenes)))
    ax.set_xticklabels([s.replace(", ", ",\n", 1) for s in scenes], fontsize=8)
    ax.set_ylim(0, 1.08)
    ax.set_ylabel("share of pixels within ±1 frame")
    ax.set_title("Focal sweep on the simulator's scenes (256×192, sim-voicecoil)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(sys.argv[2], dpi=110)


if __name__ == "__main__":
    main()
