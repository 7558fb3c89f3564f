"""The shipped units: `systemd-analyze verify` accepts them (ExecStart pointed at the built daemon),
`systemd-analyze security` scores the service at most 2.0, and psfcamd, traced through a sweep
capture with its pipeline run and a TCP listener, makes only system calls the unit's
SystemCallFilter allows and opens only sockets of RestrictAddressFamilies."""

import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import unittest

from daemon_fixture import PSFCAMD, SOURCE, Daemon

UNIT = os.path.join(SOURCE, "systemd", "psfcamd.service")
MAX_EXPOSURE = 2.0  # docs/deployment.md


def unit_settings(key):
    with open(UNIT) as f:
        return [line.split("=", 1)[1].strip() for line in f if line.startswith(key + "=")]


@unittest.skipUnless(shutil.which("systemd-analyze"), "systemd-analyze not installed")
class SystemdUnits(unittest.TestCase):
    def test_units_verify(self):
        tmp = tempfile.mkdtemp(prefix="psfcam-units-")
        try:
            for unit in ("psfcamd.service", "psfcamd.socket"):
                with open(os.path.join(SOURCE, "systemd", unit)) as f:
                    text = f.read()
                text = text.replace("/usr/bin/psfcamd", os.path.abspath(PSFCAMD))
                with open(os.path.join(tmp, unit), "w") as f:
                    f.write(text)
            r = subprocess.run(["systemd-analyze", "verify", "--man=no",
                                os.path.join(tmp, "psfcamd.service"), os.path.join(tmp, "psfcamd.socket")],
                               capture_output=True, text=True, timeout=60, cwd=tmp)
            # Only the sandbox's missing psfcam user or group may be reported; anything else about
            # the units (an unknown key, a bad value, a missing binary) is a problem.
            problems = [l for l in (r.stdout + r.stderr).splitlines()
                        if l.strip() and not re.search(r"(user|group) .?psfcam", l, re.IGNORECASE)]
            self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
            self.assertEqual(problems, [], "\n".join(problems))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def test_service_has_the_required_settings(self):
        with open(UNIT) as f:
            text = f.read()
        for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=psfcam", "RuntimeDirectory=",
                    "StateDirectory=", "NoNewPrivileges=yes", "ProtectSystem=strict", "ProtectHome=yes",
                    "PrivateTmp=yes", "DeviceAllow=", "UMask=0027"):
            self.assertIn(key, text)

    def test_exposure_score_is_at_most_two(self):
        r = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", UNIT], capture_output=True,
                           text=True, timeout=60)
        m = re.search(r"Overall exposure level for psfcamd\.service: (\d+\.\d+)", r.stdout)
        self.assertIsNotNone(m, r.stdout + r.stderr)
        self.assertLessEqual(float(m.group(1)), MAX_EXPOSURE, r.stdout)


def expand(name, seen=None):
    """A syscall or @group as systemd-analyze syscall-filter resolves it, groups expanded."""
    if not name.startswith("@"):
        return {name}
    seen = set() if seen is None else seen
    if name in seen:
        return set()
    seen.add(name)
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager", name], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    calls = set()
    for line in out.splitlines()[1:]:
        line = line.strip()
        if line and not line.startswith("#"):
            calls |= expand(line, seen)
    return calls


def allowed_syscalls():
    """The unit's SystemCallFilter= lines in order: an allow list, then ~ entries taken out of it."""
    allowed = set()
    for value in unit_settings("SystemCallFilter"):
        deny = value.startswith("~")
        names = set()
        for item in value.lstrip("~").split():
            names |= expand(item)
        allowed = allowed - names if deny else allowed | names
    return allowed


@unittest.skipUnless(shutil.which("strace") and shutil.which("systemd-analyze"), "strace or systemd-analyze missing")
class SandboxedSyscalls(unittest.TestCase):
    """What the hardened unit would refuse, found without PID 1: the daemon runs under strace."""

    @classmethod
    def setUpClass(cls):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cls.d = Daemon(overrides={"tcp": {"enabled": True, "listen": f"127.0.0.1:{port}", "token": "t" * 24}})
        trace = os.path.join(cls.d.dir, "strace.log")
        cls.d.log = open(cls.d.log_path, "ab")
        cls.d.proc = subprocess.Popen(["strace", "-f", "-qq", "-o", trace, PSFCAMD, "--config", cls.d.config_path],
                                      stdout=cls.d.log, stderr=subprocess.STDOUT)
        try:
            cls.exercise(cls.d)
            # system.shutdown, not a signal: strace would take a SIGTERM meant for the daemon.
            cls.rc = cls.d.proc.wait(timeout=120)
        finally:
            if cls.d.proc.poll() is None:
                cls.d.proc.send_signal(signal.SIGKILL)  # strace kills the daemon it started
                cls.d.proc.wait(timeout=30)
            cls.d.log.close()
        with open(trace, errors="replace") as f:
            cls.trace = f.read().splitlines()

    @classmethod
    def exercise(cls, d):
        import psfcam
        from daemon_fixture import wait_until
        wait_until(lambda: os.path.exists(d.sock), 60, "psfcamd under strace")
        with psfcam.Client(d.sock, timeout=120) as c:
            c.call("system.status")
            final = c.capture("sweep", {"z_min_m": 0.4})
            assert final["state"] == "done", final
            c.call("session.describe", {"session": final["session"]})
            c.call("system.shutdown")

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.d.dir, ignore_errors=True)

    def test_the_traced_daemon_worked_and_stopped_cleanly(self):
        self.assertEqual(self.rc, 0, self.d.read_log())
        self.assertGreater(len(self.trace), 1000)

    def test_every_system_call_is_allowed_by_the_unit(self):
        used = set()
        for line in self.trace:
            m = re.match(r"^\d+ +([a-z0-9_]+)\(", line)
            if m:
                used.add(m.group(1))
        self.assertIn("openat", used)
        denied = sorted(used - allowed_syscalls() - {"execve"})  # execve: strace starting the daemon
        self.assertEqual(denied, [], "the unit's SystemCallFilter would refuse these")

    def test_every_socket_is_of_an_allowed_family(self):
        allowed = set(unit_settings("RestrictAddressFamilies")[0].split())
        families = {m.group(1) for line in self.trace for m in [re.match(r"^\d+ +socket\((AF_[A-Z0-9]+)", line)] if m}
        self.assertIn("AF_UNIX", families)
        self.assertIn("AF_INET", families)
        self.assertEqual(families - allowed, set())


if __name__ == "__main__":
    unittest.main()
