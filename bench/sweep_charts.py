#!/usr/bin/env python3
"""Speed-vs-accuracy charts of the focal-sweep pipeline.

Usage: bench/sweep_charts.py POINTS.json OUT_DIR
POINTS.json comes from `sweep_bench --charts POINTS.json` (Release build); OUT_DIR gets
speed_accuracy.png, stage_times.png and points.md.
"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__)
        return 2
    data = json.loads(Path(sys.argv[1]).read_text())
    out = Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    pts = data["points"]
    w = data["workload"]
    title = f"{w['frames']} frames {w['width']}x{w['height']} {w['bits']}-bit, {data['threads']} threads"
    if "load_average_1min" in data:
        lo, hi = data["load_average_1min"]
        title += f", load average {lo:.1f} → {hi:.1f}"

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for p in pts:
        colour = "tab:blue" if p["method"] == "zhou" else "tab:orange"
        ax.scatter(p["seconds"], p["within1_all"], color=colour, marker="o")
        ax.scatter(p["seconds"], p["within1_textured"], color=colour, marker="x")
        ax.annotate(p["config"], (p["seconds"], p["within1_all"]), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    ax.axvline(1.5, color="grey", ls="--", lw=0.8)
    ax.axhline(0.95, color="grey", ls=":", lw=0.8)
    ax.axhline(0.90, color="grey", ls=":", lw=0.8)
    ax.set_xlabel("wall time, stabilise → depth (s)")
    ax.set_ylabel("fraction of pixels within ±1 frame (o all, x textured)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "speed_accuracy.png", dpi=120)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    stages = sorted({s for p in pts for s in p["stage_ms"]})
    bottom = [0.0] * len(pts)
    for s in stages:
        vals = [p["stage_ms"].get(s, 0.0) for p in pts]
        ax.barh([p["config"] for p in pts], vals, left=bottom, label=s)
        bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_xlabel("ms")
    ax.legend(fontsize=7)
    ax.set_title("per-stage time, " + title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "stage_times.png", dpi=120)

    lines = ["| config | s | within ±1 all | within ±1 textured | all-in-focus PSNR dB | peak RSS MB |",
             "|---|---|---|---|---|---|"]
    for p in pts:
        lines.append(f"| {p['config']} | {p['seconds']:.3f} | {p['within1_all']:.3f} | "
                     f"{p['within1_textured']:.3f} | {p['aif_psnr_db']:.2f} | {p['peak_rss_mb']:.0f} |")
    (out / "points.md").write_text(title + "\n\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
