#!/usr/bin/python3
"""`make charts`: speed against accuracy on the independent suite, per mode.

Renders the suite's scenes (eval/systems.py, eval/scenes.py: real photographs on designed depth
structures, exact truth) for a mode — focal sweeps (`sweep`), the coded aperture pair (`pair`) or
the diffuser pair (`diffusion`) — runs `psfcam process <mode>` on every scene with each
configuration of eval/frontier_<mode>.json (the presets among them, by `--preset`), scores each
run against the truth, and writes, into docs/results/frontier/ for each mode (sweep.json,
sweep.md, sweep.png, and pair.*, diffusion.*):

  <mode>.json   every run: scene, configuration, times, stage times, scores
  <mode>.md     the table (median over the scenes, inter-quartile range)
  <mode>.png    accuracy against time, the frontier, the presets, the baselines

Accuracy: sweep, pixels within ±1 frame of the true index; pair, pixels within ±1 px of the true
blur; diffusion, pixels within ±0.05 mm of the true depth.

Wall time is the `psfcam process` command as a user runs it (reading the stack, writing the
outputs), one run at a time; CPU time is that process's user + system time (both cores count);
pipeline time is report.json's total_ms. Both are medians over the
scenes; each configuration's runs are interleaved with the others' scene by scene, so a slow
moment of the machine falls on all of them alike.
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import baselines  # noqa: E402
import run_eval  # noqa: E402
import scenes  # noqa: E402
import score  # noqa: E402
import systems  # noqa: E402


def timed(args):
    """Run a command; returns (wall s, CPU s of the child: user + system, CompletedProcess)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), r


def config_args(cfg):
    args = ["--preset", cfg["preset"]] if cfg.get("preset") else []
    for k, v in cfg.get("set", {}).items():
        args += ["--set", "%s=%s" % (k, v if isinstance(v, str) else json.dumps(v))]
    return args


def run_cli(psfcam, args, out, cfg):
    """`psfcam -q ARGS --out OUT` with the configuration's options; the row with times and the report."""
    shutil.rmtree(out, ignore_errors=True)
    wall, cpu, r = timed([psfcam, "-q"] + args + config_args(cfg) + ["--out", out])
    row = {"config": cfg["name"], "wall_s": wall, "cpu_s": cpu, "ok": r.returncode == 0}
    if not row["ok"]:
        row["error"] = (r.stderr or r.stdout)[-400:]
        return row, None
    with open(os.path.join(out, "report.json")) as f:
        rep = json.load(f)
    row["pipeline_s"] = rep.get("total_ms", float("nan")) / 1000.0
    row["stages_ms"] = {st["name"]: st["ms"] for st in rep.get("stages", [])}
    if "regime" in rep:
        row["regime"] = rep["regime"]
    row["stage_metrics"] = {st["name"]: {k: v for k, v in st.get("metrics", {}).items() if isinstance(v, (int, float))}
                            for st in rep.get("stages", [])}
    return row, rep


def prepare(names, work, render_one):
    """Each scene rendered once into work/<scene>/ by render_one(name, folder) -> its facts (kept
    in rendered.json and reused by later runs)."""
    out = {}
    for name in names:
        d = os.path.join(work, name)
        done = os.path.join(d, "rendered.json")
        if not os.path.exists(done):
            shutil.rmtree(d, ignore_errors=True)
            os.makedirs(d)
            facts = render_one(name, d)
            with open(done, "w") as f:
                json.dump(dict(facts, scene=name), f)
            print("frontier: rendered %s" % name, flush=True)
        out[name] = d
    return out


# ---- sweep: the sessions are rendered once and kept under the work folder ----

def sweep_scenes():
    return [sc.name for sc in scenes.depth_scenes((64, 64))]


def sweep_prepare(names, size, work):
    """Each scene's input session under work/<scene>/input."""
    def render_one(name, d):
        sc = scenes.depth_scenes((size + 2 * run_eval.MARGIN,) * 2, [name])[0]
        # The seed `make eval` gives the scene: the same noise and shake.
        r = systems.render_sweep(sc, run_eval.MARGIN, np.random.default_rng(100 + sweep_scenes().index(name)))
        run_eval.write_sweep_session(os.path.join(d, "input"), r, size)
        return {"size": size, "frames": len(r["frames"])}
    return prepare(names, work, render_one)


def sweep_truth(d):
    t = os.path.join(d, "input", "truth")
    return {k: run_eval.read(os.path.join(t, k + ".tif")) for k in ("index", "sharp")}


def sweep_run(psfcam, d, cfg):
    out = os.path.join(d, "out-" + cfg["name"].replace(" ", "_").replace("/", "-"))
    row, rep = run_cli(psfcam, ["process", "sweep", "--input", os.path.join(d, "input")], out, cfg)
    if rep is not None:
        tr = sweep_truth(d)
        idx, aif, conf = (run_eval.read(os.path.join(out, n)) for n in ("index.tif", "allfocus.tif", "confidence.tif"))
        row.update(score.index_scores(idx, tr["index"], conf, cfg.get("tolerance", 1.0)))
        row["psnr"] = score.psnr(aif, tr["sharp"])
    shutil.rmtree(out, ignore_errors=True)  # the scores are kept; the images would fill the disk
    return row


def sweep_baselines(d):
    import tifffile
    frames = tifffile.imread(os.path.join(d, "input", "frames.tif"))
    top = 2 ** systems.SWEEP["bits"] - 1
    tr = sweep_truth(d)
    rows = []
    t = time.perf_counter()
    vidx, vaif = baselines.varlap_index([f.astype(np.float64) / top for f in frames])
    row = {"config": "variance of Laplacian", "wall_s": time.perf_counter() - t, "ok": True, "baseline": True}
    row.update(score.index_scores(vidx, tr["index"]))
    row["psnr"] = score.psnr(vaif, tr["sharp"])
    rows.append(row)
    t = time.perf_counter()
    try:
        eaif = baselines.enfuse_allfocus(list(frames), systems.SWEEP["bits"])
        rows.append({"config": "enfuse", "wall_s": time.perf_counter() - t, "ok": True, "baseline": True,
                     "psnr": score.psnr(eaif, tr["sharp"])})
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        rows.append({"config": "enfuse", "ok": False, "baseline": True, "error": str(e)[:200]})
    return rows


# ---- coded pair: the optimised pair of the bank (eval's first DFD system), rendered per run ----

def pair_scenes():
    return [sc.name for sc in scenes.depth_scenes((64, 64)) if sc.name != "moving-rocket"]


def pair_prepare(names, size, work):
    system = systems.pair_systems()[0]

    def render_one(name, d):
        sc = scenes.depth_scenes((size + 2 * run_eval.MARGIN,) * 2, [name])[0]
        rng = np.random.default_rng(200 + 10 * pair_scenes().index(name))
        p = systems.render_pair(sc, system, run_eval.MARGIN, rng)
        run_eval.write_pair_files(d, p, size)
        return {"size": size, "blur_range": p["blur_range"], "patterns": p["patterns"], "focus_a_m": p["focus_a_m"],
                "focus_b_m": p["focus_b_m"]}
    return prepare(names, work, render_one)


def pair_run(psfcam, d, cfg):
    with open(os.path.join(d, "rendered.json")) as f:
        p = json.load(f)
    lo, hi = p["blur_range"]
    args = ["process", "coded-pair", "--input", os.path.join(d, "A.tif"), os.path.join(d, "B.tif"), "--apertures",
            run_eval.aperture_arg(p["patterns"][0]), run_eval.aperture_arg(p["patterns"][1]), "--blur-range",
            "%g:%g" % (lo, hi), "--rig", os.path.join(d, "rig.json"), "--set", "focus_distance_m=%.6f" % p["focus_a_m"]]
    out = os.path.join(d, "out-" + cfg["name"].replace(" ", "_").replace("/", "-"))
    row, rep = run_cli(psfcam, args, out, cfg)
    if rep is not None:
        t = os.path.join(d, "truth")
        blur, aif, conf = (run_eval.read(os.path.join(out, n)) for n in ("blur.tif", "allfocus.tif", "confidence.tif"))
        row.update(score.index_scores(blur, run_eval.read(os.path.join(t, "blur.tif")), conf))
        row["psnr"] = score.psnr(aif, run_eval.read(os.path.join(t, "sharp.tif"))) if aif is not None else float("nan")
        row["hypotheses"] = rep.get("hypotheses_used")
    shutil.rmtree(out, ignore_errors=True)
    return row


def pair_baselines(d):
    return []  # the circular pair and two focal planes are other systems: `make eval` scores them


# ---- diffusion pair ----

def diffusion_scenes():
    return [sc["name"] for sc in scenes.cards_scenes((64, 64))]


def diffusion_prepare(names, size, work):
    def render_one(name, d):
        sc = scenes.cards_scenes((size + 2 * run_eval.MARGIN,) * 2, [name], run_eval.MARGIN)[0]
        r = systems.render_diffusion(sc, run_eval.MARGIN, np.random.default_rng(300 + diffusion_scenes().index(name)))
        run_eval.write_diffusion_files(d, r, size)
        return {"size": size, "depths": [float(z) for z in r["depths"]]}
    return prepare(names, work, render_one)


def diffusion_run(psfcam, d, cfg):
    args = ["process", "diffusion-pair", "--input", os.path.join(d, "clear.tif"), os.path.join(d, "diffused.tif"),
            "--rig", os.path.join(d, "rig.json")]
    out = os.path.join(d, "out-" + cfg["name"].replace(" ", "_").replace("/", "-"))
    row, rep = run_cli(psfcam, args, out, cfg)
    if rep is not None:
        with open(os.path.join(d, "rendered.json")) as f:
            depths = json.load(f)["depths"]
        t = os.path.join(d, "truth")
        truth_mm, card = run_eval.read(os.path.join(t, "depth.tif")), run_eval.read(os.path.join(t, "card.tif"))
        depth, conf = run_eval.read(os.path.join(out, "depth.tif")), run_eval.read(os.path.join(out, "confidence.tif"))
        row.update(score.card_scores(depth, card, depths))
        valid = score.inner(np.isfinite(truth_mm))
        err = score.inner(np.abs(depth - truth_mm))
        right = valid & np.isfinite(err) & (err <= 0.05)
        row["within"] = float(right.sum() / max(1, valid.sum()))
        row["mae"] = float(np.nanmedian(err[valid])) if valid.any() else float("nan")
        row.update(score.confidence_split(score.inner(conf), right, score.inner(np.isfinite(depth)) & valid))
    shutil.rmtree(out, ignore_errors=True)
    return row


def diffusion_baselines(d):
    import tifffile
    top = 2 ** systems.DIFFUSION["bits"] - 1
    clear = tifffile.imread(os.path.join(d, "clear.tif")).astype(np.float64) / top
    diffused = tifffile.imread(os.path.join(d, "diffused.tif")).astype(np.float64) / top
    truth_mm = run_eval.read(os.path.join(d, "truth", "depth.tif"))
    t = time.perf_counter()
    bf = baselines.diffusion_bruteforce(clear, diffused)
    row = {"config": "brute-force size search", "wall_s": time.perf_counter() - t, "ok": True, "baseline": True}
    valid = score.inner(np.isfinite(truth_mm))
    err = score.inner(np.abs(bf - truth_mm))
    row["within"] = float((valid & np.isfinite(err) & (err <= 0.05)).sum() / max(1, valid.sum()))
    row["mae"] = float(np.nanmedian(err[valid]))
    return [row]


MODES = {
    "sweep": {"scenes": sweep_scenes, "prepare": sweep_prepare, "run": sweep_run, "baselines": sweep_baselines,
              "command": "psfcam process sweep", "accuracy": "pixels within ±1 frame of the true index",
              "mae": "MAE frames", "marks": {"psfcam DoG (method=dog)": ("s", "tab:orange"),
                                             "variance of Laplacian": ("D", "tab:red")}},
    "pair": {"scenes": pair_scenes, "prepare": pair_prepare, "run": pair_run, "baselines": pair_baselines,
             "command": "psfcam process coded-pair", "accuracy": "pixels within ±1 px of the true blur",
             "mae": "MAE px", "marks": {}},
    "diffusion": {"scenes": diffusion_scenes, "prepare": diffusion_prepare, "run": diffusion_run,
                  "baselines": diffusion_baselines, "command": "psfcam process diffusion-pair",
                  "accuracy": "pixels within ±0.05 mm of the true depth", "mae": "median |error| mm",
                  "marks": {"brute-force size search": ("D", "tab:red")}},
}

def q(values, p):
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.percentile(v, p)) if v else float("nan")


def summarise(rows, configs):
    out = []
    names = [c["name"] for c in configs] + sorted({r["config"] for r in rows if r.get("baseline")})
    for name in names:
        rs = [r for r in rows if r["config"] == name]
        ok = [r for r in rs if r["ok"]]
        cfg = next((c for c in configs if c["name"] == name), {})
        s = {"config": name, "runs": len(rs), "failed": len(rs) - len(ok), "baseline": bool(rs and rs[0].get("baseline")),
             "preset": cfg.get("preset", ""), "set": cfg.get("set", {}), "note": cfg.get("note", "")}
        for r in ok:
            if "stages_ms" in r:
                r["stages_s"] = sum(r["stages_ms"].values()) / 1000.0
        for key in ("wall_s", "cpu_s", "pipeline_s", "stages_s", "within", "mae", "psnr", "conf_ratio", "conf_hi_acc", "conf_hi_share"):
            vals = [r.get(key) for r in ok]
            s[key] = q(vals, 50)
            s[key + "_q1"] = q(vals, 25)
            s[key + "_q3"] = q(vals, 75)
        out.append(s)
    return out


def pareto(points):
    """Indices of the points no other point beats on both time (lower) and accuracy (higher)."""
    keep = []
    for i, (t, a) in enumerate(points):
        if not (np.isfinite(t) and np.isfinite(a)):
            continue
        if not any((t2 <= t and a2 >= a) and (t2 < t or a2 > a) for j, (t2, a2) in enumerate(points) if j != i):
            keep.append(i)
    return sorted(keep, key=lambda i: points[i][0])


TIME_LABEL = {"wall_s": "wall time of `%s`, s", "cpu_s": "CPU time (user + system) of `%s`, s",
              "pipeline_s": "pipeline time (report.json total_ms) of `%s`, s"}


def chart(summary, path, title, machine, mode, tkey):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    m = MODES[mode]
    fig, ax = plt.subplots(figsize=(8.5, 5.2), dpi=110)
    cfgs = [s for s in summary if not s["baseline"] and np.isfinite(s["within"]) and np.isfinite(s[tkey])]
    # A configuration whose all-in-focus image loses more than 3 dB against the defaults is drawn
    # hollow and kept off the frontier: it buys its index accuracy or speed with the other output
    # (the sweep without stabilisation loses 5.7 dB on the shaken scenes).
    bal = next((s for s in cfgs if s["config"] == "balanced"), None)
    floor = bal["psnr"] - 3.0 if bal is not None and np.isfinite(bal["psnr"]) else -np.inf
    lossy = [s for s in cfgs if np.isfinite(s["psnr"]) and s["psnr"] < floor]
    cfgs = [s for s in cfgs if s not in lossy]
    pts = [(s[tkey], s["within"]) for s in cfgs]
    front = pareto(pts)
    ax.plot([p[0] for p in pts], [p[1] for p in pts], "o", color="0.65", ms=4, zorder=2,
            label="configurations tried")
    if lossy:
        ax.plot([s[tkey] for s in lossy], [s["within"] for s in lossy], "o", mfc="none", mec="0.5", ms=5, zorder=2,
                label="all-in-focus PSNR > 3 dB below balanced")
    if front:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "-", color="tab:blue", lw=1.2, zorder=3,
                label="frontier")
    for s in cfgs:
        if s["preset"] and not s["set"]:
            ax.errorbar(s[tkey], s["within"], xerr=[[s[tkey] - s[tkey + "_q1"]], [s[tkey + "_q3"] - s[tkey]]],
                        yerr=[[s["within"] - s["within_q1"]], [s["within_q3"] - s["within"]]], fmt="o",
                        color="tab:blue", ms=7, capsize=3, elinewidth=0.8, zorder=5)
            ax.annotate(s["preset"], (s[tkey], s["within"]), textcoords="offset points", xytext=(7, 5),
                        fontsize=9, color="tab:blue", weight="bold")
    for s in summary:
        name = s["config"]
        t = s[tkey] if np.isfinite(s[tkey]) else s["wall_s"]
        if name in m["marks"] and np.isfinite(s["within"]) and np.isfinite(t):
            mk, c = m["marks"][name]
            ax.plot(t, s["within"], mk, color=c, ms=7, zorder=4,
                    label=name + ("" if np.isfinite(s[tkey]) else " (wall time)"))
    ax.set_xscale("log")
    ax.set_xlabel((TIME_LABEL[tkey] % m["command"]) + " (median over scenes; log)")
    ax.set_ylabel(m["accuracy"] + " (median)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.text(0.01, 0.01, machine, transform=ax.transAxes, fontsize=7, color="0.4")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return [cfgs[i]["config"] for i in front]


def table(summary, front_names, nscenes, size, machine, mode):
    m = MODES[mode]
    lines = ["| configuration | wall s | CPU s | pipeline s | stages s | accuracy | %s | PSNR dB | confidence ratio | "
             "on the frontier | what it changes |" % m["mae"], "|---|---|---|---|---|---|---|---|---|---|---|"]

    def cell(s, k, fmt):
        v = s[k]
        if not np.isfinite(v):
            return "—"
        return (fmt % v) + (" (%s–%s)" % (fmt % s[k + "_q1"], fmt % s[k + "_q3"]) if k in ("wall_s", "within") else "")

    for s in summary:
        what = s["note"] or ", ".join("%s=%s" % kv for kv in s["set"].items()) or ("`--preset %s`" % s["preset"]
                                                                                     if s["preset"] else "")
        lines.append("| %s | %s | %s | %s | %s | %s | %s | %s | %s | %s | %s |" % (
            s["config"], cell(s, "wall_s", "%.3f"), cell(s, "cpu_s", "%.3f"), cell(s, "pipeline_s", "%.3f"),
            cell(s, "stages_s", "%.3f"),
            cell(s, "within", "%.3f"), cell(s, "mae", "%.3f"), cell(s, "psnr", "%.1f"), cell(s, "conf_ratio", "%.2f"),
            "yes" if s["config"] in front_names else "", what))
    head = ("%s: %d scenes of the independent suite at %d×%d (eval/README.md); accuracy = %s; medians over the "
            "scenes (inter-quartile range in brackets). Times: wall and CPU (user + system) of the command, "
            "pipeline = report.json's total_ms (reading the input and writing the results included, process "
            "start-up not), stages = the sum of the report's stage times (the computation alone). %s.\n\n" % (
                m["command"], nscenes, size, size, m["accuracy"], machine))
    return head + "\n".join(lines) + "\n"


def suite_args(doc):
    """The options frontier.py and model_order.py share: modes, binary, size, scenes, work folder."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default="sweep,pair,diffusion")
    ap.add_argument("--psfcam", default=os.path.join(HERE, "..", "build", "default", "tools", "psfcam"))
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--scenes", default="", help="comma-separated scene names (default: every scene of the mode)")
    ap.add_argument("--work", default=os.path.join(HERE, "..", "build", "frontier"))
    return ap


def main():
    ap = suite_args(__doc__)
    ap.add_argument("--only", default="", help="configuration names, comma-separated (default: all)")
    ap.add_argument("--time", default="pipeline_s", choices=sorted(TIME_LABEL), help="the chart's time axis")
    ap.add_argument("--docs", default=os.path.join(HERE, "..", "docs", "results", "frontier"),
                    help="where MODE.{json,md,png} go ('' = do not write)")
    ap.add_argument("--merge", action="store_true",
                    help="run only the --only configurations and put their runs into the MODE.json already in "
                         "--docs (replacing their earlier runs), then redraw")
    ap.add_argument("--replot", action="store_true",
                    help="redraw MODE.png and MODE.md from the MODE.json already in --docs (runs nothing)")
    a = ap.parse_args()
    if a.replot:
        for mode in a.modes.split(","):
            with open(os.path.join(a.docs, mode + ".json")) as f:
                d = json.load(f)
            with open(os.path.join(HERE, "frontier_%s.json" % mode)) as f:
                configs = json.load(f)["configurations"]
            summary = summarise(d["runs"], configs)
            write_docs(mode, summary, d["runs"], d["scenes"], d["size"], d["machine"], a.docs, d["time_axis"])
        return
    if not os.path.exists(a.psfcam):
        sys.exit("frontier: %s not found: run `make build` first (or give --psfcam)" % a.psfcam)
    failed = 0
    for mode in a.modes.split(","):
        failed += run_mode(mode, a)
    sys.exit(1 if failed else 0)


def run_mode(mode, a):
    m = MODES[mode]
    with open(os.path.join(HERE, "frontier_%s.json" % mode)) as f:
        configs = json.load(f)["configurations"]
    if a.only:
        configs = [c for c in configs if c["name"] in a.only.split(",")]
    names = m["scenes"]()
    if a.scenes:
        names = [n for n in names if n in a.scenes.split(",")]
    work = os.path.join(a.work, mode)
    os.makedirs(work, exist_ok=True)
    dirs = m["prepare"](names, a.size, work)
    rows = []
    t0 = time.time()
    for n, name in enumerate(names):
        for cfg in configs:
            row = m["run"](os.path.abspath(a.psfcam), dirs[name], cfg)
            row["scene"] = name
            rows.append(row)
        for row in ([] if a.merge else m["baselines"](dirs[name])):
            row["scene"] = name
            rows.append(row)
        print("frontier %s: %d/%d scenes (%.0f s)" % (mode, n + 1, len(names), time.time() - t0), flush=True)
    bad = [r for r in rows if not r["ok"]]
    for r in bad:
        print("frontier: %s on %s failed: %s" % (r["config"], r["scene"], r.get("error", "")), file=sys.stderr)
    machine = "%s, %d cores, %s" % (platform.machine(), os.cpu_count() or 0, time.strftime("%Y-%m-%d"))
    if a.merge:
        with open(os.path.join(HERE, "frontier_%s.json" % mode)) as f:
            every = json.load(f)["configurations"]
        with open(os.path.join(a.docs, mode + ".json")) as f:
            old = json.load(f)
        rerun = {c["name"] for c in configs}
        rows = [r for r in old["runs"] if r["config"] not in rerun] + [r for r in rows if not r.get("baseline")]
        configs = every
        names, machine = old["scenes"], old["machine"] + "; " + ", ".join(sorted(rerun)) + " rerun " + \
            time.strftime("%Y-%m-%d")
    summary = summarise(rows, configs)
    for s in summary:
        print("%-30s wall %.3f s  CPU %.3f s  pipeline %.3f s  acc %.3f  MAE %.3f  PSNR %.1f  conf %.2f" % (
            s["config"], s["wall_s"], s["cpu_s"], s["pipeline_s"], s["within"], s["mae"], s["psnr"], s["conf_ratio"]))
    if a.docs:
        write_docs(mode, summary, rows, names, a.size, machine, a.docs, a.time)
    return len(bad)


def write_docs(mode, summary, rows, names, size, machine, docs, tkey):
    os.makedirs(docs, exist_ok=True)
    title = "%s: speed against accuracy on %d independent scenes (%d×%d)" % (MODES[mode]["command"], len(names),
                                                                            size, size)
    front = chart(summary, os.path.join(docs, mode + ".png"), title, machine, mode, tkey)
    with open(os.path.join(docs, mode + ".md"), "w") as f:
        f.write(table(summary, set(front), len(names), size, machine, mode))
    with open(os.path.join(docs, mode + ".json"), "w") as f:
        json.dump({"machine": machine, "size": size, "scenes": names, "time_axis": tkey, "frontier": front,
                   "summary": summary, "runs": [{k: v for k, v in r.items() if k != "stage_metrics"} for r in rows]},
                  f, indent=1, default=float)


if __name__ == "__main__":
    main()
