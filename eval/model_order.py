#!/usr/bin/python3
"""`make charts` (its second part): the time each data-driven model-order decision saves, against
the accuracy it keeps, on the independent suite.

Each mode's defaults decide parts of their model from the data (report.json's `model_order`): the
sweep its motion model, its noise prefilter and its pyramid levels; the coded pair where its fine
hypotheses go; the diffuser pair the range of sizes it searches. eval/model_order.json lists, per
mode, runs that force one decision (or all of them) to its largest model. Every scene of the suite
(the scenes eval/frontier.py renders, kept in the same work folder) is run with the defaults and
with each forced configuration, in turn, scene by scene. For each decision and scene:

  time saved     = 1 − pipeline time of the defaults / pipeline time forced (report.json total_ms,
                   the median of --repeat rounds, 3, each running every configuration in turn)
  accuracy kept  = accuracy of the defaults − accuracy forced (the share of pixels right: ±1 frame,
                   ±1 px, ±0.05 mm as in frontier.py), in points of that share

Writes docs/results/model_order/{model_order.json, model_order.png, table.md}; the reading of
them is docs/results/model_order/README.md.
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import frontier  # noqa: E402

DEFAULTS = {"name": "defaults"}


def run_mode(mode, forced, a):
    """Rows of (scene, configuration, pipeline_s, within, psnr) for the defaults and each forced run."""
    m = frontier.MODES[mode]
    names = m["scenes"]()
    if a.scenes:
        names = [n for n in names if n in a.scenes.split(",")]
    dirs = m["prepare"](names, a.size, os.path.join(a.work, mode))
    rows = []
    t0 = time.time()
    for n, name in enumerate(names):
        # rounds of every configuration in turn; the median time of the rounds (the scores do not vary)
        runs = {cfg["name"]: [] for cfg in [DEFAULTS] + forced}
        for _ in range(a.repeat):
            for cfg in [DEFAULTS] + forced:
                runs[cfg["name"]].append(m["run"](os.path.abspath(a.psfcam), dirs[name], cfg))
        for cfg_name, rs in runs.items():
            row = {k: rs[0].get(k) for k in ("config", "ok", "error", "within", "mae", "psnr")}
            row["scene"] = name
            row["ok"] = all(r["ok"] for r in rs)
            for key in ("pipeline_s", "wall_s"):
                v = [r[key] for r in rs if r.get(key) is not None]
                row[key] = float(np.median(v)) if v else None
            rows.append(row)
        print("model_order %s: %d/%d scenes (%.0f s)" % (mode, n + 1, len(names), time.time() - t0), flush=True)
    return names, rows


def effects(rows, forced):
    """Per forced configuration: each scene's time saved and accuracy kept, and their medians."""
    base = {r["scene"]: r for r in rows if r["config"] == "defaults" and r["ok"]}
    out = []
    for cfg in forced:
        per = []
        for r in rows:
            b = base.get(r["scene"])
            if r["config"] != cfg["name"] or not r["ok"] or b is None or not r.get("pipeline_s"):
                continue
            e = {"scene": r["scene"], "time_saved": 1.0 - b["pipeline_s"] / r["pipeline_s"],
                 "seconds_saved": r["pipeline_s"] - b["pipeline_s"], "accuracy_kept": b["within"] - r["within"]}
            if b.get("psnr") is not None and r.get("psnr") is not None:
                e["psnr_kept_db"] = b["psnr"] - r["psnr"]
            per.append(e)
        s = {"config": cfg["name"], "set": cfg.get("set", {}), "scenes": per}
        for key in ("time_saved", "seconds_saved", "accuracy_kept", "psnr_kept_db"):
            v = [e[key] for e in per if e.get(key) is not None and np.isfinite(e[key])]
            s[key] = float(np.median(v)) if v else float("nan")
            s[key + "_q1"] = float(np.percentile(v, 25)) if v else float("nan")
            s[key + "_q3"] = float(np.percentile(v, 75)) if v else float("nan")
        out.append(s)
    return out


def chart(results, path, machine):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    modes = [m for m in results if results[m]["effects"]]
    fig, axes = plt.subplots(1, len(modes), figsize=(5.2 * len(modes), 4.6), dpi=110, squeeze=False)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:red"]
    for ax, mode in zip(axes[0], modes):
        for k, s in enumerate(results[mode]["effects"]):
            c = colours[k % len(colours)]
            xs = [100 * e["time_saved"] for e in s["scenes"]]
            ys = [100 * e["accuracy_kept"] for e in s["scenes"]]
            ax.plot(xs, ys, ".", color=c, alpha=0.45, ms=5)
            ax.errorbar(100 * s["time_saved"], 100 * s["accuracy_kept"],
                        xerr=[[100 * (s["time_saved"] - s["time_saved_q1"])],
                              [100 * (s["time_saved_q3"] - s["time_saved"])]],
                        yerr=[[100 * (s["accuracy_kept"] - s["accuracy_kept_q1"])],
                              [100 * (s["accuracy_kept_q3"] - s["accuracy_kept"])]],
                        fmt="o", color=c, ms=7, capsize=3, elinewidth=0.8, label=s["config"])
        ax.axhline(0, color="0.3", lw=0.8)
        ax.axvline(0, color="0.3", lw=0.8)
        ax.set_xlabel("time saved by the decision, % of the forced run's pipeline time")
        ax.set_ylabel("accuracy kept, points (defaults − forced)\n%s" % frontier.MODES[mode]["accuracy"], fontsize=8)
        ax.set_title("%s (%d scenes)" % (frontier.MODES[mode]["command"], len(results[mode]["scenes"])), fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.text(0.01, 0.005, machine + "; small dots: scenes, large: medians with inter-quartile bars; above 0: the "
             "chosen model is more accurate than the forced one", fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path)
    plt.close(fig)


def table(results):
    lines = ["| mode | decision forced | time saved (median, IQR) | s saved | accuracy kept, points | "
             "all-in-focus PSNR kept, dB |", "|---|---|---|---|---|---|"]
    for mode, r in results.items():
        for s in r["effects"]:
            lines.append("| %s | %s | %.0f %% (%.0f – %.0f) | %.3f | %+.2f (%+.2f – %+.2f) | %s |" % (
                mode, s["config"], 100 * s["time_saved"], 100 * s["time_saved_q1"], 100 * s["time_saved_q3"],
                s["seconds_saved"], 100 * s["accuracy_kept"], 100 * s["accuracy_kept_q1"],
                100 * s["accuracy_kept_q3"], "%+.2f" % s["psnr_kept_db"] if np.isfinite(s["psnr_kept_db"]) else "—"))
    return "\n".join(lines) + "\n"


def main():
    ap = frontier.suite_args(__doc__)
    ap.add_argument("--repeat", type=int, default=3, help="rounds per scene; times are their medians")
    ap.add_argument("--docs", default=os.path.join(HERE, "..", "docs", "results", "model_order"),
                    help="where model_order.{json,png} go ('' = do not write)")
    ap.add_argument("--replot", action="store_true", help="redraw the chart and table from model_order.json in --docs")
    a = ap.parse_args()
    if a.replot:
        with open(os.path.join(a.docs, "model_order.json")) as f:
            d = json.load(f)
        write_docs(a.docs, d["results"], d["machine"], d["size"])
        return
    if not os.path.exists(a.psfcam):
        sys.exit("model_order: %s not found: run `make build` first (or give --psfcam)" % a.psfcam)
    with open(os.path.join(HERE, "model_order.json")) as f:
        plan = json.load(f)
    results, failed = {}, 0
    for mode in a.modes.split(","):
        forced = plan.get(mode, [])
        if not forced:
            continue
        names, rows = run_mode(mode, forced, a)
        for r in rows:
            if not r["ok"]:
                failed += 1
                print("model_order: %s on %s failed: %s" % (r["config"], r["scene"], r.get("error")), file=sys.stderr)
        results[mode] = {"scenes": names, "runs": rows, "effects": effects(rows, forced)}
    machine = "%s, %d cores, %s" % (platform.machine(), os.cpu_count() or 0, time.strftime("%Y-%m-%d"))
    print(table(results))
    if a.docs and results:
        write_docs(a.docs, results, machine, a.size)
    sys.exit(1 if failed else 0)


def write_docs(docs, results, machine, size):
    os.makedirs(docs, exist_ok=True)
    chart(results, os.path.join(docs, "model_order.png"), machine)
    with open(os.path.join(docs, "model_order.json"), "w") as f:
        json.dump({"machine": machine, "size": size, "results": results}, f, indent=1, default=float)
    with open(os.path.join(docs, "table.md"), "w") as f:
        f.write("Measured on %s, %d×%d scenes (eval/model_order.py).\n\n" % (machine, size, size) + table(results))


if __name__ == "__main__":
    main()
