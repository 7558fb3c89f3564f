"""Starts psfcamd in a temporary folder on the simulated rig, and stops it (used by the system tests)."""

import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import unittest

import psfcam

BUILD = os.environ.get("PSFCAM_BUILD_DIR", os.path.join(os.path.dirname(__file__), "..", "..", "build", "default"))
SOURCE = os.environ.get("PSFCAM_SOURCE_DIR", os.path.join(os.path.dirname(__file__), "..", ".."))
PSFCAMD = os.path.join(BUILD, "daemon", "psfcamd")
PSFCAM = os.path.join(BUILD, "tools", "psfcam")


def rig_path(name):
    return os.path.join(SOURCE, "config", "rigs", name + ".json")


def small_rig(name, width=320, height=256):
    """A shipped rig profile with a smaller simulated sensor, so tests render quickly."""
    with open(rig_path(name)) as f:
        rig = json.load(f)
    rig["optics"]["width"], rig["optics"]["height"] = width, height
    # One textured plane renders far faster than the layered staircase; these tests check the
    # daemon's behaviour, the pipelines' accuracy is tested elsewhere.
    rig["scene"] = {"name": "plane", "seed": 1}
    # Every test rig also has a (mock) LCoS and a motorised diffuser, so one daemon serves all modes.
    rig["devices"].setdefault("aperture", {"backend": "mock", "switch_latency_ms": 5, "max_rate_hz": 100})
    rig["devices"].setdefault("diffuser", {"backend": "mock", "motorised": True, "settle_ms": 20})
    cam = rig["devices"]["camera"]
    cam["max_width"], cam["max_height"] = width, height
    return rig


class Daemon:
    """psfcamd on a temp dir; `overrides` are merged into the config, `rig` may be a dict or a file."""

    def __init__(self, rig="sim-voicecoil", overrides=None, keep_dir=None, full_size=False):
        self.dir = keep_dir or tempfile.mkdtemp(prefix="psfcam-sys-")
        self.sock = os.path.join(self.dir, "psfcamd.sock")
        self.data = os.path.join(self.dir, "data")
        self.log_path = os.path.join(self.dir, "psfcamd.log")
        cfg = {
            "socket": self.sock,
            "data_dir": self.data,
            "rig": rig if isinstance(rig, dict) else (rig_path(rig) if full_size else small_rig(rig)),
            "aperture_bank": os.path.join(SOURCE, "config", "apertures"),
            "log_level": "debug",
        }
        for k, v in (overrides or {}).items():
            if isinstance(v, dict) and isinstance(cfg.get(k), dict):
                cfg[k].update(v)
            else:
                cfg[k] = v
        self.config_path = os.path.join(self.dir, "psfcamd.json")
        with open(self.config_path, "w") as f:
            json.dump(cfg, f)
        self.proc = None

    def start(self, timeout=20.0):
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([PSFCAMD, "--config", self.config_path], stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"psfcamd exited with {self.proc.returncode}: {self.read_log()}")
            if os.path.exists(self.sock):
                try:
                    with psfcam.Client(self.sock, timeout=5) as c:
                        c.call("system.status")
                    return self
                except (psfcam.ConnectionError_, OSError):
                    pass
            time.sleep(0.05)
        raise RuntimeError("psfcamd did not come up: " + self.read_log())

    def client(self, timeout=30.0):
        return psfcam.Client(self.sock, timeout=timeout)

    def read_log(self):
        try:
            with open(self.log_path, "rb") as f:
                return f.read().decode(errors="replace")[-4000:]
        except OSError:
            return ""

    def kill9(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        self.log.close()

    def stop(self, timeout=30.0):
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if getattr(self, "log", None) and not self.log.closed:
            self.log.close()
        return self.proc.returncode if self.proc else None

    def cleanup(self):
        self.stop()
        # Against a sanitizer build (PSFCAM_BUILD_DIR=build/tsan), a report in the log fails the test.
        try:
            with open(self.log_path, "rb") as f:
                log = f.read().decode(errors="replace")
        except OSError:
            log = ""
        report = next((l for l in log.splitlines() if "WARNING: ThreadSanitizer:" in l), None)
        shutil.rmtree(self.dir, ignore_errors=True)
        if report:
            raise AssertionError("psfcamd: " + report)

    def wait_state(self, client, states, timeout=20.0):
        deadline = time.monotonic() + timeout
        st = None
        while time.monotonic() < deadline:
            st = client.call("system.status")
            if st["state"] in states:
                return st
            time.sleep(0.05)
        raise AssertionError(f"state stayed {st and st['state']}, wanted {states}")


def run_cli(sock, *args, check=False, timeout=120):
    r = subprocess.run([PSFCAM, "--socket", sock, *args], capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"psfcam {' '.join(args)} failed ({r.returncode}): {r.stderr}")
    return r


def wait_until(predicate, timeout, what):
    """Polls `predicate` every 50 ms; fails with `what` after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for: {what}")


def wait_for_frames(client, count, timeout):
    """Reads events (subscribe to "frame" first) until `count` event.frame notifications arrived;
    fails after `timeout` seconds. Other events read meanwhile are dropped."""
    seen = 0
    deadline = time.monotonic() + timeout
    while seen < count:
        if time.monotonic() >= deadline:
            raise AssertionError(f"only {seen} of {count} frame events within {timeout} s")
        ev = client.next_event(1.0)
        if ev and ev["method"] == "event.frame":
            seen += 1


def page_means(path):
    """The mean of every page of a multi-page TIFF (read by Debian's python3-tifffile in a
    subprocess, whichever python runs the tests)."""
    code = ("import sys, tifffile\n"
            "with tifffile.TiffFile(sys.argv[1]) as t:\n"
            "    print(' '.join(repr(float(p.asarray().astype('float64').mean())) for p in t.pages))\n")
    r = subprocess.run(["/usr/bin/python3", "-c", code, path], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return [float(x) for x in r.stdout.split()]


def tifffile_warnings(path):
    """Pages tifffile reads and the warnings it logs (run in a subprocess: tifffile logs, not raises)."""
    code = ("import logging, sys, warnings, tifffile\n"
            "logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format='LOG %(message)s')\n"
            "warnings.simplefilter('always')\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    with tifffile.TiffFile(sys.argv[1]) as t:\n"
            "        n = len(t.pages); t.asarray(key=n - 1)\n"
            "print('PAGES', n)\n"
            "for x in w: print('LOG', x.message)\n")
    # Debian's python3-tifffile (scripts/install-deps.sh), whichever python runs the tests.
    r = subprocess.run(["/usr/bin/python3", "-c", code, path], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    pages = int([l for l in r.stdout.splitlines() if l.startswith("PAGES")][0].split()[1])
    logs = [l for l in (r.stdout + r.stderr).splitlines() if l.startswith("LOG") or "warn" in l.lower()]
    return pages, logs


def tiffinfo_messages(path):
    """libtiff's own reader: tiffinfo prints its warnings and errors on stderr."""
    r = subprocess.run(["tiffinfo", path], capture_output=True, text=True, timeout=60)
    return r.stdout.count("TIFF Directory at offset"), r.stderr.strip()


class DaemonTestCase(unittest.TestCase):
    """Tests that share one psfcamd on the default simulated rig (self.d), started for the class and
    stopped after it."""

    @classmethod
    def setUpClass(cls):
        cls.d = Daemon().start()

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()
