#!/usr/bin/env python3
"""Memory soak: back-to-back 20-frame sweeps, each processed, on the full-size simulated voice-coil
rig (1280 x 1024), with psfcamd's resident memory (VmRSS) sampled after every capture.

    soak.py BUILD [--captures N] [--out DIR]
    soak.py BUILD --hold-scene [--captures N]

Each session is deleted after it is measured, so the disk stays bounded. Prints one table row
(first, after the first 10, last and highest RSS, and the slope over the second half in MB per 100
captures), and a row with the wait from each sweep's last frame to its results on disk (the job
result's pipeline.after_last_frame_ms) and psfcamd's peak RSS and writes DIR/soak.csv and DIR/soak.png (RSS against capture number, with the 400 MB
budget). Part of `make bench` (bench/run.sh) with PSFCAM_SOAK_CAPTURES captures (default 50).
With --hold-scene: the wait after the last frame of sweeps whose range holds the scene (the
soak's own sweep ends in front of it), and the stages' median times.
"""
import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "clients", "python"))
import psfcam  # noqa: E402

BUDGET_MB = 400.0
FRAMES = 20


def rss_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS for pid %d" % pid)


def hwm_mb(pid):
    """The process's peak resident memory (VmHWM) so far."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def sweep_params(c):
    """Sweep params whose plan has FRAMES frames on this rig (the near limit is searched)."""
    lo, hi = 0.12, 5.0  # metres: nearer gives more frames
    for _ in range(40):
        z = (lo * hi) ** 0.5
        n = c.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": z}})["frame_count"]
        if n == FRAMES:
            return {"z_min_m": z}
        lo, hi = (z, hi) if n > FRAMES else (lo, z)
    raise RuntimeError(f"no near limit gives a {FRAMES}-frame sweep (last {n} at {z:.3f} m)")


def slope_per_100(ys):
    """Least-squares slope of the second half, in MB per 100 captures."""
    half = ys[len(ys) // 2:]
    if len(half) < 2:
        return float("nan")
    xs = range(len(half))
    mx, my = sum(xs) / len(half), sum(half) / len(half)
    sxx = sum((x - mx) ** 2 for x in xs)
    return 100.0 * sum((x - mx) * (y - my) for x, y in zip(xs, half)) / sxx


def chart(path, rss):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(range(1, len(rss) + 1), rss, marker=".", label="psfcamd RSS")
    ax.axhline(BUDGET_MB, color="red", linestyle="--", label=f"budget {BUDGET_MB:.0f} MB")
    ax.set_xlabel("capture (20-frame 1280x1024 sweep, processed)")
    ax.set_ylabel("RSS after the capture (MB)")
    ax.set_ylim(0, max(max(rss), BUDGET_MB) * 1.1)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


@contextlib.contextmanager
def running_daemon(build, rig, prefix):
    """psfcamd on `rig` (a profile path or a dict) in a temp folder, its socket ready or the daemon
    gone: yields (socket path, the process). Stopped after, its log shown when it did not exit
    cleanly, and the folder removed."""
    tmp = tempfile.mkdtemp(prefix=prefix)
    sock = os.path.join(tmp, "psfcamd.sock")
    with open(os.path.join(tmp, "psfcamd.json"), "w") as f:
        json.dump({"socket": sock, "data_dir": os.path.join(tmp, "data"), "log_level": "warn", "rig": rig}, f)
    log = open(os.path.join(tmp, "psfcamd.log"), "wb")
    d = subprocess.Popen([os.path.join(build, "daemon", "psfcamd"), "--config", os.path.join(tmp, "psfcamd.json")],
                         stdout=log, stderr=subprocess.STDOUT)
    try:
        for _ in range(200):
            if os.path.exists(sock) or d.poll() is not None:
                break
            time.sleep(0.05)
        yield sock, d
    finally:
        d.terminate()
        d.wait(timeout=30)
        log.close()
        if d.returncode not in (0, -15):
            with open(os.path.join(tmp, "psfcamd.log"), errors="replace") as f:
                sys.stderr.write(f.read()[-4000:])
        shutil.rmtree(tmp, ignore_errors=True)


# A 20-frame sweep whose range holds the simulated staircase (0.144-0.324 m): frames come into
# focus and, the rig being still, the stabiliser leaves them unwarped, so the in-focus image
# accumulated while they arrived is used. The soak's own sweep (its near limit searched for 20
# frames up to the rig's far limit) ends in front of the scene: no frame is in focus.
HOLD_SCENE = {"z_min_m": 0.21, "z_max_m": 0.5}


def hold_scene(build, captures):
    """The wait after the last frame of `captures` sweeps that hold the scene, and the median time
    of each pipeline stage: one table row."""
    rig = os.path.join(ROOT, "config", "rigs", "sim-voicecoil.json")
    waits, stages = [], {}
    with running_daemon(build, rig, "psfcam-hold-") as (sock, d):
        with psfcam.Client(sock, timeout=300) as c:
            n = c.call("capture.plan", {"mode": "sweep", "params": HOLD_SCENE})["frame_count"]
            for i in range(captures):
                final = c.capture("sweep", HOLD_SCENE, process=True)
                if final["state"] != "done":
                    raise RuntimeError(f"capture {i + 1}: {final}")
                p = final["result"]["pipeline"]
                waits.append(p["after_last_frame_ms"])
                for st in p["stages"]:
                    stages.setdefault(st["name"], []).append(st.get("ms", 0.0))
                c.call("session.delete", {"session": final["session"]})
                sys.stderr.write(f"\rhold-scene: {i + 1}/{captures} captures")
    sys.stderr.write("\n")
    waits.sort()
    med = {k: sorted(v)[len(v) // 2] for k, v in stages.items()}
    top = ", ".join(f"{k} {v:.0f}" for k, v in sorted(med.items(), key=lambda kv: -kv[1])[:7])
    print(f"| after the last frame, {n}-frame sweeps holding the scene ({HOLD_SCENE['z_min_m']}-"
          f"{HOLD_SCENE['z_max_m']} m), {len(waits)} captures | p50 {waits[len(waits) // 2]:.0f} ms | "
          f"p90 {waits[int(0.9 * (len(waits) - 1))]:.0f} ms | max {waits[-1]:.0f} ms | "
          f"stage medians ms: {top} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("build")
    ap.add_argument("--captures", type=int, default=int(os.environ.get("PSFCAM_SOAK_CAPTURES", "50")))
    ap.add_argument("--out", default=None)
    ap.add_argument("--hold-scene", action="store_true",
                    help="only the wait after the last frame, on sweeps that hold the scene")
    a = ap.parse_args()
    if a.hold_scene:
        hold_scene(a.build, a.captures)
        return
    out = a.out or a.build
    os.makedirs(out, exist_ok=True)
    rss, waits, started = [], [], time.monotonic()
    rig = os.path.join(ROOT, "config", "rigs", "sim-voicecoil.json")
    with running_daemon(a.build, rig, "psfcam-soak-") as (sock, d):
        with psfcam.Client(sock, timeout=300) as c:
            params = sweep_params(c)
            for i in range(a.captures):
                final = c.capture("sweep", params, process=True)
                if final["state"] != "done":
                    raise RuntimeError(f"capture {i + 1}: {final}")
                rss.append(rss_mb(d.pid))
                wait = final.get("result", {}).get("pipeline", {}).get("after_last_frame_ms")
                if wait is not None:
                    waits.append(wait)
                c.call("session.delete", {"session": final["session"]})
                sys.stderr.write(f"\rsoak: {i + 1}/{a.captures} captures, RSS {rss[-1]:.0f} MB")
        sys.stderr.write("\n")
        peak = hwm_mb(d.pid)
    with open(os.path.join(out, "soak.csv"), "w") as f:
        f.write("capture,rss_mb\n")
        f.writelines(f"{i + 1},{r:.1f}\n" for i, r in enumerate(rss))
    drew = chart(os.path.join(out, "soak.png"), rss)
    tenth = rss[min(9, len(rss) - 1)]
    print(f"| memory soak, {len(rss)} x {FRAMES}-frame 1280x1024 sweeps processed | RSS first {rss[0]:.0f} MB | "
          f"after 10 {tenth:.0f} MB | last {rss[-1]:.0f} MB | max {max(rss):.0f} MB | "
          f"slope {slope_per_100(rss):+.1f} MB/100 | budget {BUDGET_MB:.0f} MB "
          f"{'held' if max(rss) <= BUDGET_MB else 'NOT held'} | {time.monotonic() - started:.0f} s |")
    if waits:
        waits.sort()
        print(f"| after the last frame: results on disk | p50 {waits[len(waits) // 2]:.0f} ms | "
              f"p90 {waits[int(0.9 * (len(waits) - 1))]:.0f} ms | max {waits[-1]:.0f} ms | "
              f"psfcamd peak RSS {peak:.0f} MB (VmHWM) |")
    print(f"soak: {os.path.join(out, 'soak.csv')}" + (f", {os.path.join(out, 'soak.png')}" if drew else ""))


if __name__ == "__main__":
    main()
