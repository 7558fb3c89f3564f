#!/usr/bin/python3
"""Breakdown maps (`make breakdown`): each method on one scene of the independent suite, one factor
at a time pushed until the method fails, then noise and contrast together on a grid.

Factors: sensor noise (full well → σ at half scale), texture contrast (each layer's radiance scaled
about its mean), hand shake per frame (sweep), frames per depth range (sweep: the circle of
confusion c that sets the frame step 2cN, scored at ±1 frame of the default c = 2 px plan),
misregistration of the pair (coded pair). Every run is
`psfcam process ...` with its default settings; the scores are those of `make eval` (eval/score.py).
A method *breaks* at the first level where its share of right pixels falls below half of its share
at the mildest level (the diffusion's per-pixel ±0.05 mm is below one half even there). At every level
the map also records the mean calibrated confidence, the share of pixels that are confidently
wrong (confidence ≥ 0.5 and wrong) and the `regime` the report declares.

Writes docs/results/breakdown/{README.md, <method>.png, breakdown.json}.
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import frontier  # noqa: E402
import report  # noqa: E402
import run_eval  # noqa: E402
import scenes  # noqa: E402
import score  # noqa: E402
import systems  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402

FULL_WELLS = [500000, 50000, 10500, 2000, 500, 200]  # σ at half scale ≈ 0.001 … 0.05
CONTRASTS = [1.0, 0.3, 0.1, 0.03, 0.01, 0.003]
SHAKES = [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0]
COCS = [2.0, 3.0, 4.0, 6.0, 8.0]
MISREGISTER = [0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 12.0]
GRID_WELLS = [10500, 2000, 500]
GRID_CONTRASTS = [0.3, 0.1, 0.03]

METHODS = {
    # method: (scene, factors, system config, label of "right")
    "sweep": ("slant-astronaut", ["noise", "contrast", "shake", "frames"], systems.SWEEP, "±1 frame"),
    "pair": ("slant-astronaut", ["noise", "contrast", "misregister"], systems.PAIR, "±1 px"),
    "diffusion": ("cards-L-astronaut", ["noise", "contrast"], systems.DIFFUSION, "±0.05 mm"),
}
LEVELS = {"noise": FULL_WELLS, "contrast": CONTRASTS, "shake": SHAKES, "frames": COCS, "misregister": MISREGISTER}
AXIS = {"noise": "noise σ at half scale", "contrast": "texture contrast (× the photograph's)",
        "shake": "hand shake (px per frame)", "frames": "frame step 2cN: c (px)",
        "misregister": "misregistration of B (px)"}


def sigma_of(full_well, cfg):
    return systems.render.noise_sigma(full_well, cfg["read_e"], 0.5)


def x_value(factor, level, cfg):
    return sigma_of(level, cfg) if factor == "noise" else level


def scaled(radiance, c):
    m = float(np.mean(radiance))
    return m + c * (radiance - m)


def render_case(method, factors, size, d, seed):
    """Render the method's scene with the factors' levels ({factor: level}) into folder d."""
    name, _, base_cfg, _ = METHODS[method]
    cfg = dict(base_cfg)
    shape = (size + 2 * run_eval.MARGIN,) * 2
    if "noise" in factors:
        cfg["full_well"] = float(factors["noise"])
    if "frames" in factors:
        cfg["coc_px"] = float(factors["frames"])
    rng = np.random.default_rng(seed)
    os.makedirs(d, exist_ok=True)
    if method == "diffusion":
        sc = copy.deepcopy(scenes.cards_scenes(shape, [name], run_eval.MARGIN)[0])
        for card in sc["cards"]:
            card["radiance"] = scaled(card["radiance"], factors.get("contrast", 1.0))
        r = systems.render_diffusion(sc, run_eval.MARGIN, rng, cfg)
        run_eval.write_diffusion_files(d, r, size, cfg)
        facts = {"depths": [float(z) for z in r["depths"]]}
    else:
        sc = copy.deepcopy(scenes.depth_scenes(shape, [name])[0])
        for layer in sc.layers:
            layer["radiance"] = scaled(layer["radiance"], factors.get("contrast", 1.0))
        if "shake" in factors:
            sc.shake_px = float(factors["shake"])
        if "misregister" in factors:
            v = float(factors["misregister"]) / np.sqrt(2.0)
            sc.misregister_px = (v, -v)
        if method == "sweep":
            r = systems.render_sweep(sc, run_eval.MARGIN, rng, cfg)
            run_eval.write_sweep_session(os.path.join(d, "input"), r, size)
            facts = {"frames": len(r["frames"])}
        else:
            p = systems.render_pair(sc, systems.pair_systems(cfg)[0], run_eval.MARGIN, rng, cfg)
            run_eval.write_pair_files(d, p, size)
            with open(os.path.join(d, "rig.json"), "w") as f:
                json.dump(systems.pair_rig(cfg, width=size, height=size), f, indent=1)
            facts = {"blur_range": p["blur_range"], "patterns": p["patterns"], "focus_a_m": p["focus_a_m"],
                     "focus_b_m": p["focus_b_m"]}
    with open(os.path.join(d, "rendered.json"), "w") as f:
        json.dump(facts, f)


RUN = {"sweep": frontier.sweep_run, "pair": frontier.pair_run, "diffusion": frontier.diffusion_run}


def run_case(job):
    psfcam, method, factors, size, work, seed = job
    tag = "-".join("%s%g" % (k, v) for k, v in sorted(factors.items()))
    d = os.path.join(work, method, tag)
    render_case(method, factors, size, d, seed)
    # Fewer frames widen ±1 frame: the sweep's frames factor is scored at ±1 frame of the default
    # plan (c = 2 px), i.e. ±2/c of its own frames.
    tol = 2.0 / float(factors["frames"]) if "frames" in factors else 1.0
    row = RUN[method](psfcam, d, {"name": "default", "tolerance": tol})
    b = np.asarray(row.get("calibration_bins") or np.zeros((score.CALIBRATION_BINS, 3)), dtype=float)
    n = b[:, 0].sum()
    hi = b[score.CALIBRATION_BINS // 2:]
    row.update({"method": method, "factors": factors,
                "mean_confidence": float(b[:, 1].sum() / n) if n else float("nan"),
                "confident_wrong": float((hi[:, 0].sum() - hi[:, 2].sum()) / n) if n else float("nan"),
                "ece": score.ece(b) if n else float("nan")})
    return row


def jobs_for(method, psfcam, size, work):
    _, factors, _, _ = METHODS[method]
    out = []
    for f in factors:
        for level in LEVELS[f]:
            out.append((psfcam, method, {f: level}, size, work, 7))
    for fw in GRID_WELLS:
        for c in GRID_CONTRASTS:
            out.append((psfcam, method, {"noise": fw, "contrast": c}, size, work, 7))
    return out


def break_level(rows, factor, cfg):
    """The first level (in the factor's order, mildest first) where the share of right pixels falls
    below half of its share at the mildest level."""
    if not rows:
        return None, None
    base = rows[0].get("within", 0.0) if rows[0].get("ok") else 0.0
    for r in rows:
        if not r.get("ok") or r.get("within", 1.0) < 0.5 * base:
            return x_value(factor, r["factors"][factor], cfg), r
    return None, None


def one_factor_rows(rows, factor):
    sel = [r for r in rows if list(r["factors"]) == [factor]]
    return sorted(sel, key=lambda r: LEVELS[factor].index(r["factors"][factor]))


def chart(method, rows, path):
    _, factors, cfg, right = METHODS[method]
    fig, axes = plt.subplots(1, len(factors) + 1, figsize=(3.3 * (len(factors) + 1), 3.2))
    for ax, f in zip(axes, factors):
        sel = one_factor_rows(rows, f)
        xs = [x_value(f, r["factors"][f], cfg) for r in sel]
        ax.plot(xs, [r.get("within", np.nan) for r in sel], "o-", color="C0", label="right (%s)" % right)
        ax.plot(xs, [r["mean_confidence"] for r in sel], "s--", color="C1", label="mean confidence")
        ax.plot(xs, [r["confident_wrong"] for r in sel], "^:", color="C3", label="confidently wrong")
        x_b, _ = break_level(sel, f, cfg)
        if x_b is not None:
            ax.axvline(x_b, color="0.5", lw=1)
        if f in ("noise", "contrast"):
            ax.set_xscale("log")
        if f == "contrast":
            ax.invert_xaxis()
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel(AXIS[f], fontsize=8)
        ax.set_title(f, fontsize=10)
    axes[0].legend(fontsize=7, loc="lower left")
    ax = axes[-1]
    grid = np.full((len(GRID_WELLS), len(GRID_CONTRASTS)), np.nan)
    for r in rows:
        if sorted(r["factors"]) == ["contrast", "noise"]:
            grid[GRID_WELLS.index(r["factors"]["noise"]), GRID_CONTRASTS.index(r["factors"]["contrast"])] = r.get(
                "within", np.nan)
    im = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", origin="upper")
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            ax.text(j, i, report._f(grid[i, j], "%.2f"), ha="center", va="center", fontsize=8,
                    color="w" if grid[i, j] < 0.6 else "k")
    ax.set_xticks(range(len(GRID_CONTRASTS)), ["%g" % c for c in GRID_CONTRASTS])
    ax.set_yticks(range(len(GRID_WELLS)), ["%.3f" % sigma_of(w, cfg) for w in GRID_WELLS])
    ax.set_xlabel("contrast", fontsize=8)
    ax.set_ylabel("noise σ", fontsize=8)
    ax.set_title("right: noise × contrast", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle("%s (%s), default settings" % (method, METHODS[method][0]), fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_docs(docs, rows, size, elapsed):
    out_dir = os.path.join(docs, "breakdown")
    os.makedirs(out_dir, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = ["# Where each method breaks (`make breakdown`)", "",
             "Generated by `eval/breakdown.py` on %s, %d×%d frames, %.0f s; machine: %s. Each method runs with "
             "its default settings on one scene of the independent suite (`eval/README.md`), one factor pushed "
             "at a time, then noise and contrast together. *Right* is the `make eval` score; a method *breaks* at "
             "the first level where its share of right pixels falls below half of that at the mildest level. "
             "*Confidently wrong* = the share of pixels with calibrated confidence ≥ 0.5 that are wrong. *Regime* "
             "is what report.json declares (docs/methods.md §6)."
             % (now, size, size, elapsed, report.machine()), ""]
    for method, (scene, factors, cfg, right) in METHODS.items():
        mrows = [r for r in rows if r["method"] == method]
        if not mrows:
            continue
        lines += ["## %s (%s; right = %s)" % (method, scene, right), "", "![%s](%s.png)" % (method, method), "",
                  "| factor | level | right | mean confidence | confidently wrong | ECE | regime |", "|---" * 7 + "|"]
        for f in factors:
            for r in one_factor_rows(mrows, f):
                reg = r.get("regime") or {}
                lines.append("| %s | %s | %s | %s | %s | %s | %s |" % (
                    f, "%.4g" % x_value(f, r["factors"][f], cfg), report._f(r.get("within")),
                    report._f(r["mean_confidence"]), report._f(r["confident_wrong"]), report._f(r["ece"]),
                    (reg.get("state", "") + (": " + "; ".join(reg.get("reasons", [])) if reg.get("reasons") else ""))
                    or "—"))
        lines += ["", "Break points:", ""]
        for f in factors:
            x_b, r = break_level(one_factor_rows(mrows, f), f, cfg)
            lines.append("- %s: %s" % (f, "none within the range tried" if x_b is None else
                                       "%.4g (right %s, mean confidence %s, confidently wrong %s)" % (
                                           x_b, report._f(r.get("within")), report._f(r["mean_confidence"]),
                                           report._f(r["confident_wrong"]))))
        lines.append("")
        chart(method, mrows, os.path.join(out_dir, method + ".png"))
    lines += ["At each break point the report must say `out_of_range` with a reason and the mean confidence must be "
              "below one half: `tests/unit/pipeline/regime_test.cpp` asserts it on the simulator (sweep at contrast "
              "0.005, coded pair at contrast 0.03 and at noise far above the rig's σ, diffusion at contrast 0.01).", ""]
    with open(os.path.join(out_dir, "README.md"), "w") as f:
        f.write("\n".join(lines))
    with open(os.path.join(out_dir, "breakdown.json"), "w") as f:
        json.dump([{k: v for k, v in r.items() if k not in ("calibration_bins", "stages_ms")} for r in rows], f,
                  indent=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--psfcam", default=os.path.join(HERE, "..", "build", "default", "tools", "psfcam"))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", default=os.path.join(HERE, "..", "build", "breakdown"))
    ap.add_argument("--docs", default=os.path.join(HERE, "..", "docs", "results"))
    a = ap.parse_args()
    t0 = time.time()
    jobs = [j for m in a.methods.split(",") if m for j in jobs_for(m, os.path.abspath(a.psfcam), a.size, a.work)]
    rows = []
    with multiprocessing.Pool(a.jobs) as pool:
        for i, row in enumerate(pool.imap_unordered(run_case, jobs)):
            rows.append(row)
            print("\r[%d/%d] %s %s right %s" % (i + 1, len(jobs), row["method"], row["factors"],
                                                report._f(row.get("within"))), end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    write_docs(a.docs, rows, a.size, time.time() - t0)
    print("breakdown: %.0f s -> %s" % (time.time() - t0, os.path.join(a.docs, "breakdown")))


if __name__ == "__main__":
    main()
