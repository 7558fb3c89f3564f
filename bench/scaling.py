#!/usr/bin/python3
"""`make scaling`: cost against work. Time of `psfcam process <mode>` against the frame count and
against the megapixels, per method and per stage, with the fitted exponent.

    scaling.py BUILD [--out docs/results/scaling] [--work DIR] [--runs 3] [--big-runs 2] [--quick]

BUILD is a Release build folder (`cmake --preset release`). The inputs come from `psfcam simulate`
on its default rigs (sim-voicecoil for the sweep, sim-lcos for the pairs), one session per point:

  sweep, frames:      staircase, 1280x1024, 5, 10, 20, 40 and 60 frames, every sweep over the
                      scene's own depth range; the rig's circle of confusion (the focus step) is
                      chosen so that the plan has that many frames
  sweep, megapixels:  staircase, 20 frames, 0.3 to 12 MP (the sensor is made wider and taller at
                      the same pixel pitch, so the scene covers more pixels at the same blur)
  coded pair:         staircase at 0.8-0.92 m (as eval/calibrate.py), 0.3 to 12 MP
  diffusion pair:     cards, 0.3 to 12 MP

A pair is two images whatever the size: the pair modes have no frame count.

A series renders all its points first, then runs them in turn, round after round, so that a slow
moment of the (shared) machine falls on all points alike: one warm-up round (the page cache; FFTW
measures the plans of a new size and keeps them in a wisdom file of the work folder, so the timed
runs read them as psfcamd does after its first run of a size), then --runs timed rounds (points
from 5 MP on take part in the first --big-runs of them only); the medians are kept.
Times are report.json's: total_ms (reading the input, the stages, writing the outputs) and each
stage's ms; the sweep's reading of the stack (input.load_ms) and the writing of its outputs (the
rest of total_ms) are shown as stages "load" and "write"; for the pairs, what total_ms holds
beyond their stages (reading the pair; for diffusion also writing the outputs) as "rest". Peak RSS and CPU time (all threads) come
from wait4's rusage of the process. The load average is recorded before and after every series.

Fits: log(ms) = a + b log(work) by least squares over a series' points, per method and per stage;
b is the exponent (1 = linear). Writes into OUT: scaling.json (every run), tables.md (medians,
exponents, machine, load), time.png (time against frames and megapixels, one line per method),
sweep_stages.png and pair_stages.png (the stages).
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import tifffile  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Frame sizes: 5:4 like the reference 1280x1024, with FFT-friendly sides (factors 2, 3, 5, 7).
SIZES = [(640, 512), (960, 768), (1280, 1024), (1920, 1536), (2800, 2240), (3840, 3072)]
FRAME_COUNTS = [5, 10, 20, 40, 60]
REFERENCE = (1280, 1024)
SWEEP_FRAMES = 20
BIG_MP = 5.0  # from here on a point runs --big-runs times
CODED_SCENE = ("staircase", {"near_m": 0.8, "far_m": 0.92, "seed": 7})
DIFFUSION_SCENE = ("cards", {"seed": 7})
SWEEP_SCENE = ("staircase", {"seed": 7})
SCENE_NEAR_M = 0.144  # the staircase's nearest step (its far end is 0.324 m)
SMALL_MS = 5.0  # a stage below this at its largest point gets no exponent (timer noise)


def mp(size):
    return size[0] * size[1] / 1e6


def sets(params):
    out = []
    for k, v in params.items():
        out += ["--set", "%s=%s" % (k, v if isinstance(v, str) else json.dumps(v))]
    return out


def simulate(psfcam, scene, mode, params, out, rig=None):
    shutil.rmtree(out, ignore_errors=True)
    r = subprocess.run([psfcam, "-q", "--json", "simulate", scene, "--mode", mode, "--out", out] + sets(params) +
                       (["--rig", rig] if rig else []), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError("psfcam simulate %s failed: %s" % (scene, (r.stderr or r.stdout)[-400:]))
    with open(os.path.join(out, "meta.json")) as f:
        return len(json.load(f)["frames"])


def near_for_frames(psfcam, work, frames):
    """The sweep's near limit (m) whose plan has `frames` frames: searched on tiny renders (the
    frame count depends on the optics and the range, not on the frame size)."""
    scene, params = SWEEP_SCENE
    lo, hi = 0.05, 0.32  # nearer gives more frames; the staircase's far end is 0.324 m
    probe = os.path.join(work, "probe")
    for _ in range(40):
        z = (lo * hi) ** 0.5
        try:
            n = simulate(psfcam, scene, "sweep", dict(params, width=64, height=52, sweep_near_m=z), probe)
        except RuntimeError:
            n = None  # out of the actuator's reach: too near
        if n == frames:
            shutil.rmtree(probe, ignore_errors=True)
            return z
        if n is None or n > frames:
            lo = z
        else:
            hi = z
    raise RuntimeError("no near limit gives a %d-frame sweep" % frames)


def timed(cmd, env):
    """Run cmd; (wall s, CPU s of the process and its threads, peak RSS MB). Raises on failure."""
    t = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.monotonic() - t
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError("%s failed: %s" % (" ".join(cmd[:4]), err.decode(errors="replace")[-400:]))
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0


def stage_times(rep, mode):
    """Stage name -> ms from a report; the sweep's load and write are added as stages."""
    st = {}
    for s in rep.get("stages", []):
        st[s["name"]] = st.get(s["name"], 0.0) + float(s["ms"])
    rest = max(0.0, float(rep["total_ms"]) - sum(st.values()))
    if mode == "sweep":  # the rest is the reading of the stack and the writing of the outputs
        load = float(rep.get("input", {}).get("load_ms", 0.0))
        st = dict({"load": load}, **st)
        st["write"] = max(0.0, rest - load)
    else:  # reading the pair (and, for diffusion, writing the outputs)
        st["rest"] = rest
    return st


def truth_range(session, name, pad, floor=None):
    t = tifffile.imread(os.path.join(session, "truth", name)).astype(np.float64)
    lo, hi = float(np.nanmin(t)) - pad, float(np.nanmax(t)) + pad
    return (max(floor, lo) if floor is not None else lo), hi


def loadavg():
    return [round(x, 2) for x in os.getloadavg()]


def run_once(psfcam, cmd_args, out, env, mode, warm_up):
    """One `psfcam -q process ...` run: its times, peak RSS and report.json's stage times."""
    shutil.rmtree(out, ignore_errors=True)
    wall, cpu, rss = timed([psfcam, "-q"] + cmd_args + ["--out", out], env)
    with open(os.path.join(out, "report.json")) as f:
        rep = json.load(f)
    row = {"warm_up": warm_up, "wall_s": wall, "cpu_s": cpu, "peak_rss_mb": rss,
           "total_ms": float(rep["total_ms"]), "stages_ms": stage_times(rep, mode), "load": loadavg()}
    if "hypotheses_used" in rep:
        row["hypotheses"] = rep["hypotheses_used"]
    shutil.rmtree(out, ignore_errors=True)
    return row


def series(name, mode, work_axis, points, psfcam, work, env):
    """points: [(work value, label, render(dir) -> (process args, facts), timed runs)]. Every point
    is rendered first; then one warm-up round and the timed rounds run the points in turn, so a
    slow moment of the machine falls on all of them alike."""
    print("== %s" % name, file=sys.stderr, flush=True)
    s = {"name": name, "mode": mode, "axis": work_axis, "points": []}
    jobs = []
    for value, label, render, runs in points:
        d = os.path.join(work, "%s-%s" % (name, label))
        t = time.monotonic()
        args, facts = render(d)
        jobs.append((d, args, runs, {"work": value, "label": label, "render_s": time.monotonic() - t, "runs": [],
                                     **facts}))
    s["uptime_before"] = uptime()
    for k in range(max(j[2] for j in jobs) + 1):
        for d, args, runs, pt in jobs:
            if k <= runs:
                pt["runs"].append(run_once(psfcam, args, os.path.join(d, "out"), env, mode, k == 0))
        print("  round %d done, load %s" % (k, loadavg()), file=sys.stderr, flush=True)
    s["uptime_after"] = uptime()
    for d, args, runs, pt in jobs:
        shutil.rmtree(d, ignore_errors=True)
        pt.update(medians(pt["runs"]))
        s["points"].append(pt)
        print("  %-12s total %8.0f ms  wall %6.2f s  CPU %6.2f s  rss %6.0f MB" %
              (pt["label"], pt["total_ms"], pt["wall_s"], pt["cpu_s"], pt["peak_rss_mb"]), file=sys.stderr, flush=True)
    return s


def medians(rows):
    timed_rows = [r for r in rows if not r["warm_up"]]
    out = {k: statistics.median(r[k] for r in timed_rows) for k in ("total_ms", "wall_s", "cpu_s", "peak_rss_mb")}
    out["first_run_total_ms"] = rows[0]["total_ms"]
    out["n_runs"] = len(timed_rows)
    names = list(timed_rows[0]["stages_ms"])
    out["stages_ms"] = {n: statistics.median(r["stages_ms"].get(n, 0.0) for r in timed_rows) for n in names}
    return out


def uptime():
    r = subprocess.run(["uptime"], capture_output=True, text=True)
    return r.stdout.strip()


def fit(xs, ys):
    """(a, b) of log y = a + b log x by least squares; b is the exponent."""
    lx, ly = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    b, a = np.polyfit(lx, ly, 1)
    return float(a), float(b)


def nlogn_exponent(xs):
    """The exponent a fit over these points gives for cost ∝ n log n (n = pixels)."""
    n = np.asarray(xs, float) * 1e6
    return fit(xs, n * np.log(n))[1]


def fits(s):
    xs = [p["work"] for p in s["points"]]
    out = {"total": fit(xs, [p["total_ms"] for p in s["points"]])[1]}
    out["wall"] = fit(xs, [p["wall_s"] for p in s["points"]])[1]
    out["cpu"] = fit(xs, [p["cpu_s"] for p in s["points"]])[1]
    out["peak_rss"] = fit(xs, [p["peak_rss_mb"] for p in s["points"]])[1]
    stages = {}
    for name in s["points"][-1]["stages_ms"]:
        ys = [p["stages_ms"].get(name, 0.0) for p in s["points"]]
        if max(ys) < SMALL_MS or min(ys) <= 0:
            stages[name] = None
        else:
            stages[name] = fit(xs, ys)[1]
    out["stages"] = stages
    # The exponent over the upper half of the range alone (cache effects show here first).
    half = max(2, (len(xs) + 1) // 2)
    out["total_upper"] = fit(xs[-half:], [p["total_ms"] for p in s["points"]][-half:])[1]
    return out


# ---- the series ----

def rig_with_coc(work, coc_px):
    """sim-voicecoil with another circle of confusion: the sweep's frame step (eq 6.11) scales with it."""
    with open(os.path.join(ROOT, "config", "rigs", "sim-voicecoil.json")) as f:
        rig = json.load(f)
    rig["optics"]["coc_px"] = coc_px
    path = os.path.join(work, "sim-voicecoil-coc%.4f.json" % coc_px)
    with open(path, "w") as f:
        json.dump(rig, f)
    return path


def coc_for_frames(psfcam, work, frames):
    """The circle of confusion (px) whose sweep over the staircase's own depth range has `frames`
    frames: searched on tiny renders (the count does not depend on the frame size)."""
    scene, params = SWEEP_SCENE
    lo, hi = 0.2, 20.0  # a larger circle of confusion gives fewer frames
    probe = os.path.join(work, "probe")
    for _ in range(40):
        c = (lo * hi) ** 0.5
        n = simulate(psfcam, scene, "sweep", dict(params, width=64, height=52, sweep_near_m=SCENE_NEAR_M),
                     probe, rig_with_coc(work, c))
        if n == frames:
            shutil.rmtree(probe, ignore_errors=True)
            return c
        if n > frames:
            lo = c
        else:
            hi = c
    raise RuntimeError("no circle of confusion gives a %d-frame sweep" % frames)


def sweep_frames_points(psfcam, work, runs, counts):
    """Every sweep spans the staircase's own depth range (0.144-0.324 m), so every frame is focused
    on some part of the scene; the frame count is set by the rig's circle of confusion (the focus
    step), not by sweeping beyond the scene."""
    scene, params = SWEEP_SCENE
    pts = []
    for n in counts:
        coc = coc_for_frames(psfcam, work, n)

        def render(d, n=n, coc=coc):
            got = simulate(psfcam, scene, "sweep", dict(params, width=REFERENCE[0], height=REFERENCE[1],
                                                        sweep_near_m=SCENE_NEAR_M), d, rig_with_coc(work, coc))
            if got != n:
                raise RuntimeError("asked for %d frames, the plan has %d" % (n, got))
            return (["process", "sweep", "--input", d],
                    {"frames": n, "size": list(REFERENCE), "sweep_near_m": SCENE_NEAR_M, "coc_px": coc})
        pts.append((n, "%dframes" % n, render, runs))
    return pts


def sweep_mp_points(psfcam, work, runs, big_runs, sizes):
    scene, params = SWEEP_SCENE
    near = near_for_frames(psfcam, work, SWEEP_FRAMES)
    pts = []
    for w, h in sizes:
        def render(d, w=w, h=h):
            got = simulate(psfcam, scene, "sweep", dict(params, width=w, height=h, sweep_near_m=near), d)
            if got != SWEEP_FRAMES:
                raise RuntimeError("asked for %d frames, the plan has %d" % (SWEEP_FRAMES, got))
            return ["process", "sweep", "--input", d], {"frames": got, "size": [w, h], "sweep_near_m": near}
        pts.append((mp((w, h)), "%dx%d" % (w, h), render, big_runs if mp((w, h)) >= BIG_MP else runs))
    return pts


def truth_range_at_smallest(psfcam, work, scene, mode, params, size, truth, margin):
    """The truth's range (truth/<truth>, widened by `margin`) of the scene rendered at the smallest
    size: the pairs' blur and depth ranges do not change with the frame size, nor their hypotheses."""
    probe = os.path.join(work, mode + "-probe")
    simulate(psfcam, scene, mode, dict(params, width=size[0], height=size[1]), probe)
    lo, hi = truth_range(probe, truth, margin, floor=0.0)
    shutil.rmtree(probe, ignore_errors=True)
    return lo, hi


def pair_points(psfcam, mode, scene, params, args, meta, runs, big_runs, sizes):
    """One point a size: the pair rendered at that size and `psfcam process <mode> ARGS`."""
    pts = []
    for w, h in sizes:
        def render(d, w=w, h=h):
            simulate(psfcam, scene, mode, dict(params, width=w, height=h), d)
            return ["process", mode.replace("_", "-"), "--input", d, *args], dict(meta, size=[w, h])
        pts.append((mp((w, h)), "%dx%d" % (w, h), render, big_runs if mp((w, h)) >= BIG_MP else runs))
    return pts


def coded_points(psfcam, work, runs, big_runs, sizes):
    scene, params = CODED_SCENE
    # One blur range for every size (the truth's at the smallest, 1 px wider, as eval/calibrate.py
    # gives it).
    lo, hi = truth_range_at_smallest(psfcam, work, scene, "coded_pair", params, sizes[0], "blur.tif", 1.0)
    blur = "%.1f:%.1f" % (math.floor(lo), math.ceil(hi))
    return pair_points(psfcam, "coded_pair", scene, params, ["--blur-range", blur], {"blur_range": blur},
                       runs, big_runs, sizes)


def diffusion_points(psfcam, work, runs, big_runs, sizes):
    scene, params = DIFFUSION_SCENE
    lo, hi = truth_range_at_smallest(psfcam, work, scene, "diffusion_pair", params, sizes[0], "depth.tif", 0.5)
    depth = "%.2f:%.2f" % (lo, hi)
    return pair_points(psfcam, "diffusion_pair", scene, params, ["--depth-range", depth],
                       {"depth_range_mm": depth}, runs, big_runs, sizes)


# ---- machine, tables, charts ----

def machine():
    model, mhz = "?", "?"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name") and model == "?":
                model = line.split(":", 1)[1].strip()
            if line.startswith("cpu MHz") and mhz == "?":
                mhz = line.split(":", 1)[1].strip()
    mem = "?"
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemTotal"):
                mem = "%.0f GiB" % (int(line.split()[1]) / 1024 ** 2)
    commit = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    return {"cores": os.cpu_count(), "cpu": model, "mhz": mhz, "memory": mem, "kernel": platform.release(),
            "commit": commit, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


LABELS = {"sweep_frames": "focal sweep, 1280x1024", "sweep_mp": "focal sweep, 20 frames",
          "coded_mp": "coded aperture pair", "diffusion_mp": "diffusion pair"}


def exp_cell(b):
    return "—" if b is None else "%.2f" % b


def tables(result):
    m = result["machine"]
    lines = ["# Cost against work: the measured tables", "",
             "Written by `bench/scaling.py` (`make scaling`) on %s, commit %s; %d cores, %s (%s MHz), %s, "
             "Linux %s. Release build (`cmake --preset release`, -O3). Medians of the timed runs (the "
             "warm-up run is not among them; its total is the \"first\" column)." %
             (m["date"], m["commit"], m["cores"], m["cpu"], m["mhz"], m["memory"], m["kernel"]), ""]
    if "frames_series_machine" in result:
        lines += ["The frame-count series was run again on its own at %s (`--series sweep_frames --runs 5`), over the "
                  "scene's own depth range; the first one is kept in frames-beyond-scene.json." %
                  result["frames_series_machine"]["date"], ""]
    lines += ["## Fitted exponents", "",
              "log(time) = a + b·log(work) by least squares over each series' points; work is the frame "
              "count or the megapixels. For a cost ∝ n·log n over these megapixels the fit gives b = %.2f. "
              "\"upper half\" fits only the larger half of the points. — : the stage stays under %.0f ms." %
              (result["nlogn_exponent"], SMALL_MS), ""]
    lines += ["| series | total | upper half | wall | CPU (all threads) | peak RSS |", "|---|---|---|---|---|---|"]
    for s in result["series"]:
        f = s["fit"]
        lines.append("| %s, against %s | **%.2f** | %.2f | %.2f | %.2f | %.2f |" %
                     (LABELS[s["name"]], s["axis"], f["total"], f["total_upper"], f["wall"], f["cpu"], f["peak_rss"]))
    lines.append("")
    for s in result["series"]:
        lines += ["### %s, against %s: stages" % (LABELS[s["name"]], s["axis"]), "",
                  "| stage | b | ms at the smallest | ms at the largest |", "|---|---|---|---|"]
        for name, b in s["fit"]["stages"].items():
            lines.append("| %s | %s | %.1f | %.1f |" % (name, exp_cell(b), s["points"][0]["stages_ms"].get(name, 0.0),
                                                       s["points"][-1]["stages_ms"].get(name, 0.0)))
        lines.append("")
    lines += ["## Local exponents", "",
              "b between neighbouring points, log(t2/t1) / log(w2/w1): where in the range a cost steps up. "
              "Stages that hold at least 5 % of the total at the largest point.", ""]
    for s in result["series"]:
        pts = s["points"]
        head = ["%s→%s" % (p["label"], q["label"]) for p, q in zip(pts, pts[1:])]
        lines += ["### %s, against %s" % (LABELS[s["name"]], s["axis"]), "",
                  "| | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
        rows = [("total", [p["total_ms"] for p in pts]), ("CPU (all threads)", [p["cpu_s"] for p in pts])]
        for name in pts[-1]["stages_ms"]:
            if pts[-1]["stages_ms"][name] >= 0.05 * pts[-1]["total_ms"]:
                rows.append((name, [p["stages_ms"].get(name, 0.0) for p in pts]))
        for name, ys in rows:
            cells = ["%.2f" % (math.log(y2 / y1) / math.log(q["work"] / p["work"])) if y1 > 0 and y2 > 0 else "—"
                     for p, q, y1, y2 in zip(pts, pts[1:], ys, ys[1:])]
            lines.append("| %s | %s |" % (name, " | ".join(cells)))
        lines.append("")
    lines += ["## Medians", ""]
    for s in result["series"]:
        names = list(s["points"][-1]["stages_ms"])
        lines += ["### %s, against %s" % (LABELS[s["name"]], s["axis"]), "",
                  "Load average before: `%s`; after: `%s`." % (s["uptime_before"], s["uptime_after"]), ""]
        head = ["point", s["axis"], "runs", "total ms", "first ms", "wall s", "CPU s", "peak RSS MB", "load 1 min"]
        if any("hypotheses" in r for p in s["points"] for r in p["runs"]):
            head.append("hypotheses")
        lines += ["| " + " | ".join(head + names) + " |", "|" + "---|" * (len(head) + len(names))]
        for p in s["points"]:
            loads = [r["load"][0] for r in p["runs"] if not r["warm_up"]]
            cells = [p["label"], "%g" % round(p["work"], 3), str(p["n_runs"]), "%.0f" % p["total_ms"],
                     "%.0f" % p["first_run_total_ms"], "%.2f" % p["wall_s"], "%.2f" % p["cpu_s"],
                     "%.0f" % p["peak_rss_mb"], "%.2f–%.2f" % (min(loads), max(loads))]
            if len(head) > 9:
                cells.append(str(p["runs"][-1].get("hypotheses", "")))
            cells += ["%.1f" % p["stages_ms"].get(n, 0.0) for n in names]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_line(ax, xs, ys, label, **kw):
    a, b = fit(xs, ys)
    line, = ax.plot(xs, ys, label="%s (b = %.2f)" % (label, b), **kw)
    grid = np.geomspace(min(xs), max(xs), 50)
    ax.plot(grid, np.exp(a) * grid ** b, color=line.get_color(), lw=0.8, ls=":")


def log_axes(ax, xs):
    """Log-log axes with the points' own values as x ticks, and a grey slope-1 guide."""
    from matplotlib.ticker import NullFormatter
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(xs)
    ax.set_xticklabels(["%g" % round(x, 2) for x in xs])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="both", alpha=0.3)
    lo, hi = ax.get_ylim()
    x0, x1 = min(xs), max(xs)
    y0 = (lo * hi) ** 0.5 / (x1 / x0) ** 0.5
    ax.plot([x0, x1], [y0, y0 * x1 / x0], color="grey", lw=1, ls="--", label="slope 1 (linear)")


def charts(result, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    by = {s["name"]: s for s in result["series"]}
    m = result["machine"]
    loads = [r["load"][0] for s in result["series"] for p in s["points"] for r in p["runs"] if not r["warm_up"]]
    foot = "%s, %d cores, %s, 1-min load average %.1f–%.1f during the runs; release build; medians; " \
        "dotted: the fit log t = a + b log(work)" % (m["date"][:10], m["cores"], m["cpu"], min(loads), max(loads))

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    xs_of = {}
    if "sweep_frames" in by:
        s = by["sweep_frames"]
        xs_of[0] = [p["work"] for p in s["points"]]
        plot_line(axes[0], xs_of[0], [p["total_ms"] / 1e3 for p in s["points"]], LABELS["sweep_frames"],
                  marker="o")
    axes[0].set_title("time against frame count")
    axes[0].set_xlabel("frames")
    for name, marker in (("sweep_mp", "o"), ("coded_mp", "s"), ("diffusion_mp", "^")):
        if name in by:
            s = by[name]
            xs_of[1] = [p["work"] for p in s["points"]]
            plot_line(axes[1], xs_of[1], [p["total_ms"] / 1e3 for p in s["points"]], LABELS[name], marker=marker)
    axes[1].set_title("time against megapixels (a pair is two images)")
    axes[1].set_xlabel("megapixels")
    for i, ax in enumerate(axes):
        if i in xs_of:
            log_axes(ax, xs_of[i])
        ax.set_ylabel("psfcam process: report.json total (s)")
        ax.legend(fontsize=8)
    fig.suptitle("Cost against work")
    fig.text(0.5, 0.005, foot, ha="center", fontsize=7)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(os.path.join(out, "time.png"), dpi=100)
    plt.close(fig)

    for fname, names, title in (("sweep_stages.png", ("sweep_frames", "sweep_mp"), "focal sweep: stages"),
                                ("pair_stages.png", ("coded_mp", "diffusion_mp"), "pair modes: stages")):
        present = [n for n in names if n in by]
        if not present:
            continue
        fig, axes = plt.subplots(1, len(present), figsize=(7 * len(present), 7), squeeze=False)
        colours = plt.get_cmap("tab20").colors
        markers = "os^vD<>ph*"
        for ax, name in zip(axes[0], present):
            s = by[name]
            xs = [p["work"] for p in s["points"]]
            shown = [st for st, b in s["fit"]["stages"].items() if b is not None]
            for k, stage in enumerate(shown):
                plot_line(ax, xs, [p["stages_ms"][stage] for p in s["points"]], stage,
                          color=colours[k % len(colours)], marker=markers[k % len(markers)], ms=4)
            log_axes(ax, xs)
            ax.set_xlabel(s["axis"])
            ax.set_ylabel("stage time (ms)")
            ax.set_title(LABELS[name])
            ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.1))
        fig.suptitle(title + " (stages under %.0f ms left out)" % SMALL_MS)
        fig.text(0.5, 0.005, foot, ha="center", fontsize=7)
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        fig.savefig(os.path.join(out, fname), dpi=100)
        plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("build", nargs="?", default=os.path.join(ROOT, "build", "release"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results", "scaling"))
    ap.add_argument("--work", default="", help="work folder (default: a temporary one, removed)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per point below %g MP" % BIG_MP)
    ap.add_argument("--big-runs", type=int, default=2, help="timed runs per point from %g MP" % BIG_MP)
    ap.add_argument("--series", default="sweep_frames,sweep_mp,coded_mp,diffusion_mp")
    ap.add_argument("--quick", action="store_true", help="two points a series, one run: a check of the script")
    ap.add_argument("--replot", action="store_true", help="only redraw the charts and tables from OUT/scaling.json")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    if a.replot:
        with open(os.path.join(a.out, "scaling.json")) as f:
            result = json.load(f)
        for s in result["series"]:
            s["fit"] = fits(s)
        write(result, a.out)
        return
    psfcam = os.path.abspath(os.path.join(a.build, "tools", "psfcam"))
    work = a.work or tempfile.mkdtemp(prefix="psfcam-scaling-")
    os.makedirs(work, exist_ok=True)
    env = dict(os.environ, PSFCAM_FFTW_WISDOM=os.path.join(work, "fftw-wisdom"))
    sizes = SIZES[:2] if a.quick else SIZES
    counts = FRAME_COUNTS[:2] if a.quick else FRAME_COUNTS
    runs, big_runs = (1, 1) if a.quick else (a.runs, a.big_runs)
    makers = {"sweep_frames": ("sweep", "frames", lambda: sweep_frames_points(psfcam, work, runs, counts)),
              "sweep_mp": ("sweep", "megapixels", lambda: sweep_mp_points(psfcam, work, runs, big_runs, sizes)),
              "coded_mp": ("coded_pair", "megapixels", lambda: coded_points(psfcam, work, runs, big_runs, sizes)),
              "diffusion_mp": ("diffusion_pair", "megapixels",
                               lambda: diffusion_points(psfcam, work, runs, big_runs, sizes))}
    t0 = time.monotonic()
    result = {"machine": machine(), "runs": runs, "big_runs": big_runs, "big_mp": BIG_MP,
              "nlogn_exponent": nlogn_exponent([mp(s) for s in sizes]), "series": []}
    try:
        for name in a.series.split(","):
            mode, axis, make = makers[name]
            s = series(name, mode, axis, make(), psfcam, work, env)
            s["fit"] = fits(s)
            result["series"].append(s)
    finally:
        if not a.work:
            shutil.rmtree(work, ignore_errors=True)
    result["elapsed_s"] = time.monotonic() - t0
    write(result, a.out)
    print("scaling: %s (%.0f s)" % (a.out, result["elapsed_s"]), file=sys.stderr)


def write(result, out):
    with open(os.path.join(out, "scaling.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(out, "tables.md"), "w") as f:
        f.write(tables(result) + "\n")
    charts(result, out)


if __name__ == "__main__":
    main()
