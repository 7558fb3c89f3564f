#!/usr/bin/python3
"""focus-stack beside `psfcam process sweep` on one 20-frame 1280x1024 sweep stack: wall time, CPU
time (all threads) and peak RSS of each, both with their default settings, runs interleaved.

    focus_stack_peer.py BUILD [--runs N] [--focus-stack PATH]

The stack is the bench's reference workload (20 frames, 1280x1024, 12 bits in 16, a staircase):
`psfcam simulate staircase --mode sweep --set sweep_near_m=0.171` on the simulated voice-coil rig,
the session folder psfcam reads; its frames are then written one 16-bit TIFF each (the export of
eval/baselines.py, 12-bit data scaled to full range) for focus-stack, which takes image files.
focus-stack is named by --focus-stack or the environment variable FOCUS_STACK (built outside the
repository: eval/README.md). Part of `make bench` (bench/run.sh) when FOCUS_STACK is set.
"""
import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "eval"))

FRAMES = 20
NEAR_M = 0.171  # the staircase's sweep from here to its far end plans 20 frames on sim-voicecoil


def timed(cmd, cwd=None):
    """Run cmd; (wall s, CPU s of the process and its threads, peak RSS MB). Raises on failure."""
    t = time.monotonic()
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.monotonic() - t
    if p.returncode != 0:
        raise RuntimeError("%s failed (exit %d): %s" % (cmd[0], p.returncode, err.decode(errors="replace")[-300:]))
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0


def focus_stack_version(binary):
    try:
        r = subprocess.run([binary, "--version"], capture_output=True, text=True, timeout=30)
        text = (r.stdout + r.stderr).strip()  # it prints its version on stderr
        return text.splitlines()[0].split(",")[0] if text else "version unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "version unknown"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("build")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--focus-stack", default=os.environ.get("FOCUS_STACK", ""))
    a = ap.parse_args()
    if not a.focus_stack:
        print("focus-stack: FOCUS_STACK not set, skipped")
        return
    fs = shutil.which(a.focus_stack) or a.focus_stack
    fs = os.path.abspath(fs)
    psfcam = os.path.abspath(os.path.join(a.build, "tools", "psfcam"))
    import numpy as np
    import tifffile
    import baselines  # eval/: the frame export enfuse and focus-stack share

    work = tempfile.mkdtemp(prefix="psfcam-focus-stack-")
    try:
        stack = os.path.join(work, "stack")
        subprocess.run([psfcam, "-q", "simulate", "staircase", "--mode", "sweep", "--set", "sweep_near_m=%g" % NEAR_M,
                        "--out", stack], check=True, stdout=subprocess.DEVNULL)
        with open(os.path.join(stack, "meta.json")) as f:
            meta = json.load(f)
        bits = meta.get("bit_depth") or meta["rig"]["optics"]["bit_depth"]
        frames = tifffile.imread(os.path.join(stack, "frames.tif"))
        if frames.shape != (FRAMES, 1024, 1280):
            raise RuntimeError("the simulated stack is %s, not %d x 1024 x 1280" % (frames.shape, FRAMES))
        files = os.path.join(work, "files")
        os.makedirs(files)
        names = baselines.write_frames(list(np.asarray(frames)), bits, files)
        runs = {
            "psfcam process sweep": ([psfcam, "-q", "process", "sweep", "--input", stack, "--out",
                                      os.path.join(work, "psfcam-out")], None),
            "focus-stack": ([fs, "--output=" + os.path.join(work, "fs-allfocus.png"),
                             "--depthmap=" + os.path.join(work, "fs-depthmap.png")] + names, files),
        }
        got = {k: [] for k in runs}
        for k, (cmd, cwd) in runs.items():
            timed(cmd, cwd)  # warm: page cache, first use of the libraries
        for _ in range(a.runs):
            for k, (cmd, cwd) in runs.items():
                got[k].append(timed(cmd, cwd))
        med = {k: [statistics.median(x[i] for x in v) for i in range(3)] for k, v in got.items()}
        p, f = med["psfcam process sweep"], med["focus-stack"]
        print("| sweep 20-frame 1280x1024 stack, defaults, median of %d | psfcam process sweep wall %.2f s, CPU %.2f s, "
              "peak RSS %.0f MB | focus-stack (%s) wall %.2f s, CPU %.2f s, peak RSS %.0f MB | focus-stack / psfcam "
              "wall %.2f |" % (a.runs, p[0], p[1], p[2], focus_stack_version(fs), f[0], f[1], f[2], f[0] / p[0]))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
