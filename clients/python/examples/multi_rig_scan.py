#!/usr/bin/env python3
"""Drive several psfcamd rigs from one orchestration script, in the style of Bluesky/ophyd.

Each rig is an ophyd-like detector (stage / trigger / read / unstage); a plan is a generator of
messages that a small run engine executes; every step triggers all rigs at once and waits for all.
The run engine emits Bluesky-like documents (start, descriptor, event, stop) as JSON lines, so the
session of every rig at every step is on record for later reprocessing (`psfcam batch`).

    python3 multi_rig_scan.py --rig left=/run/psfcamd/psfcamd.sock --rig right=tcp:10.0.0.12:7878 \\
        --z-min 0.4 0.6 --documents scan.jsonl

A TCP rig's token comes from $PSFCAM_TOKEN_<NAME> (e.g. PSFCAM_TOKEN_RIGHT), else $PSFCAM_TOKEN.
With Bluesky installed, PsfcamRig's methods map onto an ophyd Device's and the plan onto a
bluesky plan (bps.trigger_and_read); this script needs only the standard library.
"""
import argparse
import json
import os
import sys
import threading
import time
import uuid

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import psfcam  # noqa: E402


class Status:
    """A minimal ophyd-style status: done/success set by the thread that waits for the job."""

    def __init__(self):
        self._done = threading.Event()
        self.success = False
        self.result = None

    def finish(self, success, result):
        self.success, self.result = success, result
        self._done.set()

    def wait(self, timeout):
        if not self._done.wait(timeout):
            raise TimeoutError("the capture did not finish in time")
        if not self.success:
            raise RuntimeError(f"capture failed: {self.result}")


class PsfcamRig:
    """One rig as an ophyd-like detector. `configure` sets the next capture's parameters."""

    def __init__(self, name, address, timeout=600.0):
        self.name, self.address, self.timeout = name, address, timeout
        self.params = {}
        self._client = None
        self._last = None

    def stage(self):
        token = os.environ.get("PSFCAM_TOKEN_" + self.name.upper(), os.environ.get("PSFCAM_TOKEN"))
        self._client = psfcam.Client(self.address, timeout=self.timeout, token=token, name="multi_rig_scan.py")
        self._client.subscribe(["done"])
        status = self._client.call("system.status")
        if status["state"] != "idle":
            raise RuntimeError(f"rig {self.name} is {status['state']}: {status.get('state_reason', '')}")

    def configure(self, params):
        self.params = dict(params)

    def trigger(self):
        status = Status()
        job = self._client.call("capture.start", {"mode": "sweep", "params": self.params})["job"]

        def wait():
            try:
                final = self._client.wait_job(job, timeout=self.timeout)
                self._last = final
                status.finish(final["state"] == "done", final)
            except Exception as e:  # noqa: BLE001 - any failure fails the status
                status.finish(False, str(e))

        threading.Thread(target=wait, daemon=True).start()
        return status

    def describe(self):
        return {f"{self.name}_session": {"source": self.address, "dtype": "string", "shape": []}}

    def read(self):
        return {f"{self.name}_session": {"value": self._last["session"], "timestamp": time.time()}}

    def unstage(self):
        if self._client:
            self._client.close()
            self._client = None


def scan(rigs, points):
    """A plan: for each point, configure every rig, trigger all, wait for all, read all."""
    yield ("open_run", {"plan_name": "scan", "points": points})
    for rig in rigs:
        yield ("stage", rig)
    for point in points:
        for rig in rigs:
            yield ("configure", rig, point)
        yield ("trigger_and_read", rigs)
    for rig in rigs:
        yield ("unstage", rig)
    yield ("close_run", {})


class RunEngine:
    """Executes plan messages and emits documents to `emit(name, doc)`."""

    def __init__(self, emit, timeout):
        self.emit, self.timeout = emit, timeout
        self.uid = None
        self.seq = 0

    def __call__(self, plan):
        staged = []
        try:
            for msg in plan:
                getattr(self, "_" + msg[0])(*msg[1:], staged=staged)
        except BaseException as e:
            for rig in staged:
                rig.unstage()
            self.emit("stop", {"run_start": self.uid, "exit_status": "fail", "reason": str(e), "time": time.time()})
            raise

    def _open_run(self, md, staged):
        self.uid = str(uuid.uuid4())
        self.emit("start", dict(md, uid=self.uid, time=time.time()))

    def _stage(self, rig, staged):
        rig.stage()
        staged.append(rig)

    def _configure(self, rig, params, staged):
        rig.configure(params)

    def _trigger_and_read(self, rigs, staged):
        if self.seq == 0:
            keys = {}
            for rig in rigs:
                keys.update(rig.describe())
            self.emit("descriptor", {"run_start": self.uid, "data_keys": keys, "time": time.time()})
        statuses = [rig.trigger() for rig in rigs]  # all rigs capture at once
        for s in statuses:
            s.wait(self.timeout)
        self.seq += 1
        data = {}
        for rig in rigs:
            data.update({k: v["value"] for k, v in rig.read().items()})
        self.emit("event", {"run_start": self.uid, "seq_num": self.seq, "data": data, "time": time.time()})

    def _unstage(self, rig, staged):
        rig.unstage()
        staged.remove(rig)

    def _close_run(self, md, staged):
        self.emit("stop", {"run_start": self.uid, "exit_status": "success", "num_events": self.seq, "time": time.time()})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", action="append", required=True, metavar="NAME=ADDRESS",
                    help="a rig: socket path, unix:PATH or tcp:HOST:PORT (repeatable)")
    ap.add_argument("--z-min", type=float, nargs="+", default=[0.4], help="nearest depth (m) of each step's sweep")
    ap.add_argument("--set", action="append", default=[], metavar="K=V", help="another sweep parameter (JSON value)")
    ap.add_argument("--documents", default="", help="append the run's documents to this JSON-lines file")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds a step may take")
    args = ap.parse_args()

    rigs = []
    for spec in args.rig:
        name, sep, address = spec.partition("=")
        if not sep or not name or not address:
            ap.error(f"--rig: expected NAME=ADDRESS, got {spec!r}")
        rigs.append(PsfcamRig(name, address, args.timeout))
    extra = {}
    for kv in args.set:
        k, sep, v = kv.partition("=")
        if not sep:
            ap.error(f"--set: expected K=V, got {kv!r}")
        try:
            extra[k] = json.loads(v)
        except ValueError:
            extra[k] = v
    points = [dict(extra, z_min_m=z) for z in args.z_min]

    out = open(args.documents, "a") if args.documents else None

    def emit(name, doc):
        line = json.dumps([name, doc])
        print(line)
        if out:
            out.write(line + "\n")
            out.flush()

    try:
        RunEngine(emit, args.timeout)(scan(rigs, points))
    except (psfcam.RpcError, psfcam.ConnectionError_, RuntimeError, TimeoutError) as e:
        print(f"multi_rig_scan: {e}", file=sys.stderr)
        return 1
    finally:
        if out:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
