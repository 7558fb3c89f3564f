#!/usr/bin/python3
"""Figure for docs/results/coded/staircase.md from `coded_staircase --data=FILE.json`.

Top rows: the true depth and the three methods' depth maps (thesis noise protocol, default prior)
for the strong and the weak texture, on one colour scale. Bottom row: the middle image row of each
map against the truth. Needs numpy and matplotlib (Debian's python3-numpy, python3-matplotlib).

  /usr/bin/python3 bench/coded_staircase_plot.py DATA.json OUT.png [PROTOCOL]
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

METHODS = ["coded_pair", "circular_pair", "two_focal_planes"]
TITLES = {"coded_pair": "optimised coded pair", "circular_pair": "circular pair (ratio 1.5)",
          "two_focal_planes": "two focal planes"}


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    data = json.load(open(sys.argv[1]))
    protocol = sys.argv[3] if len(sys.argv) > 3 else "thesis"
    runs = {(r["texture"], r["method"]): r for r in data["runs"] if r["protocol"] == protocol}
    textures = [t for t in ("strong", "weak") if (t, "coded_pair") in runs][:2]
    fig, axes = plt.subplots(len(textures) + 1, 4, figsize=(13, 2.6 * len(textures) + 3.0), layout="constrained",
                             gridspec_kw={"height_ratios": [1] * len(textures) + [1.3]})
    lo, hi = 0.7, 1.9
    border = data.get("border_px", 16)
    for i, tex in enumerate(textures):
        truth = np.array(runs[(tex, "coded_pair")]["truth_map_m"], dtype=float)
        stride = runs[(tex, "coded_pair")]["stride"]
        b = max(1, border // stride)
        im = axes[i, 0].imshow(truth, vmin=lo, vmax=hi, cmap="viridis")
        axes[i, 0].set_title(f"{tex} texture: true depth")
        for j, m in enumerate(METHODS, start=1):
            r = runs[(tex, m)]
            d = np.array(r["depth_map_m"], dtype=float)
            axes[i, j].imshow(d, vmin=lo, vmax=hi, cmap="viridis")
            axes[i, j].add_patch(plt.Rectangle((b, b), d.shape[1] - 2 * b, d.shape[0] - 2 * b, fill=False,
                                               ec="w", lw=0.6, ls="--"))
            axes[i, j].set_title(f"{TITLES[m]}\nRMSE {r['depth_rmse_mm']:.0f} mm", fontsize=9)
        for ax in axes[i]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axes[:len(textures), :].ravel().tolist(), shrink=0.9, label="depth (m)")
    # row slices
    for k, tex in enumerate(textures):
        ax = axes[-1, 2 * k]
        ax2 = axes[-1, 2 * k + 1]
        r0 = runs[(tex, "coded_pair")]
        x = np.arange(len(r0["truth_row_m"]))
        ax.plot(x, np.array(r0["truth_row_m"]) * 1e3, "k-", lw=2, label="truth")
        for m, c in zip(METHODS, ("C3", "C0", "C2")):
            ax.plot(x, np.array(runs[(tex, m)]["depth_row_m"]) * 1e3, c, lw=0.8, label=TITLES[m])
            ax2.plot(x, np.abs(np.array(runs[(tex, m)]["depth_row_m"]) - np.array(r0["truth_row_m"])) * 1e3, c,
                     lw=0.8, label=TITLES[m])
        ax.set_title(f"{tex}: depth along row {r0['row']}", fontsize=9)
        ax.set_xlabel("x (px)")
        ax.set_ylabel("depth (mm)")
        ax.set_ylim(600, 2000)
        ax2.set_title(f"{tex}: |depth error| along row {r0['row']}", fontsize=9)
        ax2.set_xlabel("x (px)")
        ax2.set_ylabel("mm")
        ax2.set_yscale("symlog", linthresh=10)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"Staircase, 50 mm f/{data['f_number']}, 10 µm pixels, {data['width']}×{data['height']}, "
                 f"σ = {data['sigma']} ({protocol} protocol, seed {data['seed']})", fontsize=11)
    fig.savefig(sys.argv[2], dpi=80)
    print("wrote", sys.argv[2])


if __name__ == "__main__":
    main()
