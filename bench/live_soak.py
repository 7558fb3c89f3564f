#!/usr/bin/env python3
"""Live-capture soak: back-to-back processed sweeps at 120 fps on the full-size simulated voice-coil
rig (1280 x 1024) with its camera on the host's clock ("clock": "real": pre-rendered pictures,
delivered and stamped in real time, a bounded pool of buffers), so a daemon that falls behind
shows late or dropped frames.

    live_soak.py BUILD [--seconds S] [--buffers N] [--out DIR]

Each capture is a sweep with process=true: every frame is verified against its slot, saved and
pushed into the live in-focus accumulation as it arrives (the daemon's per-frame work), and the
pipeline finishes the session after the last frame; the next sweep starts when it is done. A
sweep, not one long capture: the daemon's captures are sweeps of a planned length (their buffers
are allocated for the whole plan), so a soak is many of them. Captures run until S seconds of wall
time have passed (default 60); the frames streamed in that time are fewer than S x 120, since
positioning, the run-up and the pipeline run between sweeps (the row says how many seconds of
frames were streamed). A first sweep after start-up runs before the clock starts and is reported
on its own row (it pays the daemon's first-use costs). Each row: sweeps, frames expected and saved, late, dropped, missing,
duplicate, the camera's underruns, and the per-frame handling time (the daemon's frame loop, from
taking a frame off the camera to being ready for the next) and queue lag (from the frame's arrival
stamp to the loop taking it) as p50 / p99 / max over all frames. Writes DIR/live_soak.json (the
per-frame lists). Part of `make bench` (bench/run.sh).
"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "clients", "python"))
import psfcam  # noqa: E402
from soak import running_daemon  # noqa: E402  (bench/: the daemon set-up both soaks share)

FPS = 120
COUNTERS = ("expected", "acquired", "saved", "late", "dropped", "missing", "duplicate")


def rig(buffers):
    with open(os.path.join(ROOT, "config", "rigs", "sim-voicecoil.json")) as f:
        r = json.load(f)
    r["devices"]["camera"].update({"clock": "real", "buffers": buffers})
    return r


def quantiles(xs):
    if not xs:
        return "n/a"
    xs = sorted(xs)
    return f"{xs[len(xs) // 2]:.1f} / {xs[int(0.99 * (len(xs) - 1))]:.1f} / {xs[-1]:.1f} ms"


class Tally:
    """Counters, the camera's underruns and the per-frame timings over a series of sweeps."""

    def __init__(self):
        self.sweeps, self.totals, self.underruns = 0, dict.fromkeys(COUNTERS, 0), 0
        self.handling, self.lag, self.save, self.push, self.reasons = [], [], [], [], {}

    def sweep(self, c, params):
        before = c.call("device.describe", {"name": "camera"})["counters"]["underruns"]
        final = c.capture("sweep", params, process=True)
        if final["state"] != "done":
            raise RuntimeError(f"sweep {self.sweeps + 1}: {final}")
        meta = c.call("session.describe", {"session": final["session"]})["meta"]
        for k in COUNTERS:
            self.totals[k] += meta["counters"][k]
        self.underruns += c.call("device.describe", {"name": "camera"})["counters"]["underruns"] - before
        timing = final["result"]["frame_timing_ms"]
        self.handling += timing["handling"]
        self.lag += timing["queue_lag"]
        self.save += timing.get("save", [])
        self.push += timing.get("live_push", [])
        for slot in (s for s in meta["slots"] if not s["ok"]):
            for why in slot["reasons"]:
                self.reasons[why.split(":")[0]] = self.reasons.get(why.split(":")[0], 0) + 1
        c.call("session.delete", {"session": final["session"]})
        self.sweeps += 1

    def row(self, what):
        t = self.totals
        return (f"| {what}: {self.sweeps} x {t['expected'] // max(self.sweeps, 1)}-frame 1280x1024 sweeps at "
                f"{FPS} fps ({t['saved'] / FPS:.1f} s of frames) | frames {t['saved']} of {t['expected']} | "
                f"late {t['late']} | dropped {t['dropped']} | missing {t['missing']} | duplicate {t['duplicate']} | "
                f"underruns {self.underruns} | handling p50/p99/max {quantiles(self.handling)} | "
                f"of which save {quantiles(self.save)}, live push {quantiles(self.push)} | "
                f"queue lag {quantiles(self.lag)} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("build")
    ap.add_argument("--seconds", type=float, default=float(os.environ.get("PSFCAM_LIVE_SOAK_SECONDS", "60")))
    ap.add_argument("--buffers", type=int, default=8,
                    help="cap on the simulated camera's buffers (default 8, 67 ms of frames at 120 fps; "
                         "the daemon asks for the plan's frames + 16)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    out = a.out or a.build
    os.makedirs(out, exist_ok=True)
    first, soak, load_before, wall, pool = Tally(), Tally(), None, 0.0, None
    with running_daemon(a.build, rig(a.buffers), "psfcam-live-soak-") as (sock, _):
        with psfcam.Client(sock, timeout=300) as c:
            params = {"frame_rate_hz": FPS}
            # The first sweep after start-up pays the daemon's first-use costs (its live buffers'
            # and the session files' first pages); it is reported on its own row.
            first.sweep(c, params)
            pool = c.call("device.describe", {"name": "camera"})["buffers"]
            load_before = os.getloadavg()
            started = time.monotonic()
            while time.monotonic() - started < a.seconds:
                soak.sweep(c, params)
                sys.stderr.write(f"\rlive soak: {time.monotonic() - started:.0f} s, {soak.sweeps} sweeps, "
                                 f"{soak.totals['saved']} frames, {soak.totals['late']} late, "
                                 f"{soak.totals['dropped']} dropped")
            wall = time.monotonic() - started
        sys.stderr.write("\n")
    load_after = os.getloadavg()
    result = {"seconds": wall, "fps": FPS, "buffers": a.buffers, "pool": pool, "first_sweep": first.__dict__,
              "soak": soak.__dict__, "loadavg_before": load_before, "loadavg_after": load_after}
    with open(os.path.join(out, "live_soak.json"), "w") as f:
        json.dump(result, f)
    # The pool is the least of --buffers and what the daemon asks (the plan's frames + 16).
    print(first.row(f"live capture, first sweep after start-up, {pool} buffers"))
    print(soak.row(f"live soak, {wall:.0f} s, {pool} buffers") +
          f" load {load_before[0]:.2f} -> {load_after[0]:.2f} |")
    for t in (first, soak):
        if t.reasons:
            print("failed slots by reason: " + ", ".join(f"{k} {v}" for k, v in sorted(t.reasons.items())))


if __name__ == "__main__":
    main()
