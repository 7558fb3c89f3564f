"""Small simulated sessions for the `psfcam batch` tests, and a runner for the command."""

import json
import os
import shutil
import subprocess

from daemon_fixture import PSFCAM

# 160x128 keeps a simulated sweep and its pipeline run at about a second each.
SIM_SETS = ["--set", "width=160", "--set", "height=128"]


def simulate_sessions(root, count):
    """Renders `count` sweep sessions of a textured plane under `root`; returns their folders."""
    first = os.path.join(root, "session-0")
    r = subprocess.run([PSFCAM, "--quiet", "simulate", "plane", "--mode", "sweep", "--out", first, *SIM_SETS],
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise AssertionError("psfcam simulate failed: " + r.stderr)
    sessions = [first]
    for i in range(1, count):
        sessions.append(os.path.join(root, f"session-{i}"))
        shutil.copytree(first, sessions[-1])
    return sessions


def batch(*args, cwd, env=None, timeout=300, json_output=False):
    """`psfcam [--json] batch ARGS...` in `cwd`."""
    return subprocess.run([PSFCAM, *(["--json"] if json_output else []), "batch", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env=env)


def provenance(session, label):
    with open(os.path.join(session, "reprocessed", label, "provenance.json")) as f:
        return json.load(f)
