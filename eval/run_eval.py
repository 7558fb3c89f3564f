#!/usr/bin/python3
"""`make eval`: render the scenes, run `psfcam process ...` on them as a user would (default
settings), run the baselines, score everything against the exact truth, print the table and write
docs/results/realdata.md with pictures (eval/README.md)."""

import os

# One BLAS/OpenMP thread per process: the scenes run in parallel processes (--jobs), and threaded
# BLAS on small matrices only contends for the cores.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import tifffile  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import baselines  # noqa: E402
import report  # noqa: E402
import scenes  # noqa: E402
import score  # noqa: E402
import systems  # noqa: E402

MARGIN = 48  # canvas margin: the largest blur radius (sweep: 27 px) plus shake


def cli(args, psfcam, log):
    """Run `psfcam -q ARGS`; returns (seconds, ok)."""
    t = time.time()
    r = subprocess.run([psfcam, "-q"] + args, capture_output=True, text=True, timeout=1800)
    with open(log, "a") as f:
        f.write("$ psfcam -q " + " ".join(args) + "\n" + r.stdout + r.stderr + "\n")
    return time.time() - t, r.returncode == 0


def read(path):
    return tifffile.imread(path).astype(np.float64) if os.path.exists(path) else None


def write_truth(d, **maps):
    """Ground truth beside the input (float32 TIFFs, NaN unknown), as `psfcam simulate` writes truth/."""
    os.makedirs(os.path.join(d, "truth"), exist_ok=True)
    for name, m in maps.items():
        tifffile.imwrite(os.path.join(d, "truth", name + ".tif"), np.asarray(m, dtype=np.float32))


def write_sweep_session(d, r, size):
    os.makedirs(d, exist_ok=True)
    write_truth(d, index=r["index"], depth=r["depth_m"], sharp=r["sharp"])
    tifffile.imwrite(os.path.join(d, "frames.tif"), np.stack(r["frames"]), photometric="minisblack")
    meta = {"format": "psfcam-session/1", "mode": "sweep", "status": "complete", "bit_depth": systems.SWEEP["bits"],
            "rig": systems.sweep_rig(width=size, height=size),
            "frames": [{"index": i, "focus_distance_m": z} for i, z in enumerate(r["focus_m"])]}
    with open(os.path.join(d, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)


def oracle_allfocus(r):
    """Each pixel from the frame nearest its true index, the frames shifted back by the known shake."""
    from render import shift_image
    k = len(r["frames"])
    idx = np.clip(np.round(r["index"]), 0, k - 1).astype(int)
    out = np.zeros(r["index"].shape)
    top = 2 ** systems.SWEEP["bits"] - 1
    for i, f in enumerate(r["frames"]):
        g = shift_image(f.astype(np.float64) / top, -r["shake"][i][0], -r["shake"][i][1])
        out = np.where(idx == i, g, out)
    return out


def focus_stack_row(binary, name, r, out, log):
    """focus-stack (FOCUS_STACK) on the sweep's frames with its defaults: its all-in-focus image and
    its depth map as a frame index, each at its crop's place in the middle frame's geometry (the
    rest unknown), and the wall time of its run (eval/README.md)."""
    row = {"scene": name, "system": report.FOCUS_STACK}
    try:
        secs, aif, depth, crops, cmd = baselines.focus_stack_run(binary, r["frames"], systems.SWEEP["bits"], out, log)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        return dict(row, ok=False, error=str(e)[:200])
    row.update(ok=True, seconds=secs, command=cmd, crops=crops, psnr=score.psnr(aif, r["sharp"]))
    if depth is not None:
        idx = baselines.focus_stack_index(depth, len(r["frames"]))
        row.update(score.index_scores(idx, r["index"]))
        tifffile.imwrite(os.path.join(out, "index.tif"), idx.astype(np.float32))
    return row


def run_sweep_scene(job):
    i, scene_name, size, work, psfcam = job
    sc = scenes.depth_scenes((size + 2 * MARGIN,) * 2, [scene_name])[0]
    rng = np.random.default_rng(100 + i)
    t = time.time()
    r = systems.render_sweep(sc, MARGIN, rng)
    t_render = time.time() - t
    d = os.path.join(work, "sweep", sc.name)
    write_sweep_session(os.path.join(d, "input"), r, size)
    log = os.path.join(d, "cli.log")
    runs = {"psfcam": [], "psfcam DoG (method=dog)": ["--set", "method=dog"]}
    rows, pics = [], {}
    for system, extra in runs.items():
        out = os.path.join(d, system.split()[1] if " " in system else "zhou")
        secs, ok = cli(["process", "sweep", "--input", os.path.join(d, "input"), "--out", out] + extra, psfcam, log)
        idx, aif, conf = (read(os.path.join(out, n)) for n in ("index.tif", "allfocus.tif", "confidence.tif"))
        row = {"scene": sc.name, "system": system, "ok": ok and idx is not None, "seconds": secs}
        if row["ok"]:
            row.update(score.index_scores(idx, r["index"], conf))
            row["psnr"] = score.psnr(aif, r["sharp"])
            row["classes"] = score.class_scores(idx, r["index"], r["sharp"], 1.0, conf=conf)
            pics[system] = idx
        rows.append(row)
    top = 2 ** systems.SWEEP["bits"] - 1
    t = time.time()
    vidx, vaif = baselines.varlap_index([f.astype(np.float64) / top for f in r["frames"]])
    row = {"scene": sc.name, "system": "variance of Laplacian arg-max", "ok": True, "seconds": time.time() - t}
    row.update(score.index_scores(vidx, r["index"]))
    row["psnr"] = score.psnr(vaif, r["sharp"])
    rows.append(row)
    t = time.time()
    try:
        eaif = baselines.enfuse_allfocus(r["frames"], systems.SWEEP["bits"])
        rows.append({"scene": sc.name, "system": "enfuse (all-in-focus only)", "ok": True, "seconds": time.time() - t,
                     "psnr": score.psnr(eaif, r["sharp"])})
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        rows.append({"scene": sc.name, "system": "enfuse (all-in-focus only)", "ok": False, "error": str(e)[:200]})
    fs = baselines.focus_stack_binary()
    if fs:
        rows.append(focus_stack_row(fs, sc.name, r, os.path.join(d, "focus-stack"), log))
    rows.append({"scene": sc.name, "system": "oracle (nearest frame at the true index)", "ok": True,
                 "psnr": score.psnr(oracle_allfocus(r), r["sharp"])})
    png = report.sweep_picture(sc.name, r["index"], pics.get("psfcam"), len(r["frames"]))
    return {"rows": rows, "png": png, "render_s": t_render, "frames": len(r["frames"]), "shake": sc.shake_px,
            "description": sc.description, "photos": sc.photos, "name": sc.name}


def write_pair_files(d, p, size):
    os.makedirs(d, exist_ok=True)
    write_truth(d, blur=p["blur"], depth=p["depth_m"], sharp=p["sharp"])
    scale = 65535.0 / (2 ** systems.PAIR["bits"] - 1)  # `process coded-pair` reads 16-bit files as 0..65535
    for tag in ("A", "B"):
        tifffile.imwrite(os.path.join(d, tag + ".tif"), np.round(p[tag] * scale).astype(np.uint16))
    with open(os.path.join(d, "rig.json"), "w") as f:
        json.dump(systems.pair_rig(width=size, height=size), f, indent=1)


def write_diffusion_files(d, r, size, cfg=systems.DIFFUSION):
    """The clear and diffused images, the truth (depth mm, card id) and the rig profile, in folder d."""
    os.makedirs(d, exist_ok=True)
    for tag in ("clear", "diffused"):
        tifffile.imwrite(os.path.join(d, tag + ".tif"), r[tag])
    write_truth(d, depth=r["depth_mm"], card=r["card_id"])
    with open(os.path.join(d, "rig.json"), "w") as f:
        json.dump(systems.diffusion_rig(cfg, width=size, height=size), f, indent=1)


def aperture_arg(name):
    return name if name.startswith("circular") else os.path.join(systems.APERTURES, name + ".json")


def pair_run(d, p, psfcam, extra, out_name):
    lo, hi = p["blur_range"]
    args = ["process", "coded-pair", "--input", os.path.join(d, "A.tif"), os.path.join(d, "B.tif"), "--apertures",
            aperture_arg(p["patterns"][0]), aperture_arg(p["patterns"][1]), "--blur-range", "%g:%g" % (lo, hi),
            "--rig", os.path.join(d, "rig.json"), "--set", "focus_distance_m=%.6f" % p["focus_a_m"]]
    if p["focus_b_m"] != p["focus_a_m"]:
        args += ["--set", "focus_distance_b_m=%.6f" % p["focus_b_m"]]
    out = os.path.join(d, out_name)
    secs, ok = cli(args + extra + ["--out", out], psfcam, os.path.join(d, "cli.log"))
    blur, depth, aif, conf = (read(os.path.join(out, n)) for n in ("blur.tif", "depth.tif", "allfocus.tif",
                                                                   "confidence.tif"))
    row = {"seconds": secs, "ok": ok and blur is not None}
    if row["ok"]:
        row.update(score.index_scores(blur, p["blur"], conf))
        row["depth_rmse_m"] = score.depth_rmse(depth, p["depth_m"]) if depth is not None else float("nan")
        row["classes"] = score.class_scores(blur, p["blur"], p["sharp"], 1.0, conf=conf, depth_est=depth,
                                            depth_truth=p["depth_m"])
        row["psnr"] = score.psnr(aif, p["sharp"]) if aif is not None else float("nan")
    return row, blur


def run_pair_scene(job):
    i, scene_name, size, work, psfcam = job
    sc = scenes.depth_scenes((size + 2 * MARGIN,) * 2, [scene_name])[0]
    rows, png, t_render = [], None, 0.0
    for j, system in enumerate(systems.pair_systems()):
        rng = np.random.default_rng(200 + 10 * i + j)
        t = time.time()
        p = systems.render_pair(sc, system, MARGIN, rng)
        t_render += time.time() - t
        d = os.path.join(work, "pair", sc.name, system[1] + "_" + system[2].replace(":", "-") + "_" + str(j))
        write_pair_files(d, p, size)
        row, blur = pair_run(d, p, psfcam, [], "out")
        rows.append(dict(row, scene=sc.name, system=system[0]))
        if j == 0:
            png = report.pair_picture(sc.name, p["blur"], blur)
            nd, _ = pair_run(d, p, psfcam, ["--set", "register=false"], "out-noreg")
            rows.append(dict(nd, scene=sc.name, system=system[0] + " [register=false]", nondefault=True))
    return {"rows": rows, "png": png, "render_s": t_render, "misregister": sc.misregister_px,
            "description": sc.description, "photos": sc.photos, "name": sc.name}


def run_diffusion_scene(job):
    i, scene_name, size, work, psfcam = job
    sc = scenes.cards_scenes((size + 2 * MARGIN,) * 2, [scene_name], MARGIN)[0]
    rng = np.random.default_rng(300 + i)
    t = time.time()
    r = systems.render_diffusion(sc, MARGIN, rng)
    t_render = time.time() - t
    d = os.path.join(work, "diffusion", sc["name"])
    write_diffusion_files(d, r, size)
    rows = []
    runs = [("psfcam", [], "out", False), ("psfcam [--depth-range 0.5:3]", ["--depth-range", "0.5:3"], "out-range", True)]
    est_default = None
    for system, extra, out_name, nondefault in runs:
        out = os.path.join(d, out_name)
        args = ["process", "diffusion-pair", "--input", os.path.join(d, "clear.tif"), os.path.join(d, "diffused.tif"),
                "--rig", os.path.join(d, "rig.json"), "--out", out] + extra
        secs, ok = cli(args, psfcam, os.path.join(d, "cli.log"))
        depth, conf = read(os.path.join(out, "depth.tif")), read(os.path.join(out, "confidence.tif"))
        row = {"scene": sc["name"], "system": system, "ok": ok and depth is not None, "seconds": secs,
               "nondefault": nondefault}
        if row["ok"]:
            row.update(score.card_scores(depth, r["card_id"], r["depths"]))
            right = np.abs(depth - r["depth_mm"]) <= 0.05
            row.update(score.confidence_split(score.inner(conf), score.inner(right),
                                              score.inner(np.isfinite(depth))))
            err = score.inner(np.abs(depth - r["depth_mm"]))
            row["pixel_median_err_mm"] = float(np.nanmedian(err)) if np.isfinite(err).any() else float("nan")
            if not nondefault:
                est_default = depth
        rows.append(row)
    top = 2 ** systems.DIFFUSION["bits"] - 1
    t = time.time()
    bf = baselines.diffusion_bruteforce(r["clear"] / top, r["diffused"] / top)
    row = {"scene": sc["name"], "system": "brute-force size search", "ok": True, "seconds": time.time() - t}
    row.update(score.card_scores(bf, r["card_id"], r["depths"]))
    rows.append(row)
    texture = score.card_texture(r["clear"], r["card_id"], len(r["depths"]))
    for row in rows:
        row["card_texture"] = texture
    png = report.diffusion_picture(sc["name"], r["depth_mm"], est_default)
    return {"rows": rows, "png": png, "render_s": t_render, "description": sc["description"],
            "photos": sc["photos"], "name": sc["name"], "depths": r["depths"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--psfcam", default=os.path.join(HERE, "..", "build", "default", "tools", "psfcam"))
    ap.add_argument("--size", type=int, default=512, help="frame side in px (square)")
    ap.add_argument("--scenes", default="", help="comma-separated scene names, or a number N = the first N per method")
    ap.add_argument("--methods", default="sweep,pair,diffusion")
    ap.add_argument("--work", default=os.path.join(HERE, "..", "build", "eval"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--docs", default=os.path.join(HERE, "..", "docs", "results"),
                    help="where realdata.md and realdata/*.png go ('' = do not write)")
    a = ap.parse_args()
    if not os.path.exists(a.psfcam):
        sys.exit("eval: %s not found: run `make build` first (or give --psfcam)" % a.psfcam)
    if shutil.which("enfuse") is None:
        print("eval: enfuse not found (scripts/install-deps.sh installs it); its rows will fail", file=sys.stderr)
    fs = baselines.focus_stack_binary()
    if fs and not os.access(fs, os.X_OK):
        print("eval: FOCUS_STACK=%s is not an executable file; its rows will fail" % os.environ["FOCUS_STACK"],
              file=sys.stderr)
    shutil.rmtree(a.work, ignore_errors=True)
    os.makedirs(a.work)
    t0 = time.time()
    results = {}
    lists = {"sweep": [s.name for s in scenes.depth_scenes((64, 64))],
             "pair": [s.name for s in scenes.depth_scenes((64, 64)) if s.name != "moving-rocket"],
             "diffusion": [s["name"] for s in scenes.cards_scenes((64, 64))]}
    funcs = {"sweep": run_sweep_scene, "pair": run_pair_scene, "diffusion": run_diffusion_scene}
    with multiprocessing.Pool(a.jobs) as pool:
        for method in a.methods.split(","):
            names = lists[method]
            if a.scenes.isdigit():
                names = names[:int(a.scenes)]
            elif a.scenes:
                names = [n for n in names if n in a.scenes.split(",")]
            jobs = [(i, n, a.size, os.path.abspath(a.work), os.path.abspath(a.psfcam)) for i, n in enumerate(names)]
            results[method] = pool.map(funcs[method], jobs)
    elapsed = time.time() - t0
    text = report.tables(results, a.size, elapsed)
    print(text)
    if a.docs:
        report.write_docs(a.docs, results, text, a.size, elapsed, " ".join(sys.argv[1:]))
    with open(os.path.join(a.work, "results.json"), "w") as f:
        json.dump({m: [{k: v for k, v in s.items() if k != "png"} for s in r] for m, r in results.items()}, f,
                  indent=1, default=float)


if __name__ == "__main__":
    main()
