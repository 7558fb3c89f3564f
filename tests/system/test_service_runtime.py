"""psfcamd as a systemd service, checked at run time without PID 1: socket activation through
systemd-socket-activate, and the sd_notify protocol on a test NOTIFY_SOCKET (READY, STATUS,
WATCHDOG at half of WATCHDOG_USEC, STOPPING on SIGTERM), and a hung device stopping the pings."""

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import unittest

import psfcam
from daemon_fixture import PSFCAMD, Daemon, wait_until

WATCHDOG_USEC = 1_000_000  # pings every 0.5 s; a heartbeat older than 3 s counts as a stall


class NotifySocket:
    """A datagram socket standing in for systemd's notify socket; records (time, line) pairs."""

    def __init__(self, path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.1)
        self.lines = []

    def pump(self, seconds):
        """Receives for `seconds`, returns the lines received meanwhile."""
        start = len(self.lines)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            now = time.monotonic()
            self.lines += [(now, line) for line in data.decode().splitlines() if line]
        return [line for _, line in self.lines[start:]]

    def wait_for(self, wanted, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(line == wanted for _, line in self.lines):
                return
            self.pump(0.1)
        raise AssertionError(f"no {wanted} within {timeout} s; got {[line for _, line in self.lines]}")

    def times(self, wanted):
        return [t for t, line in self.lines if line == wanted]

    def close(self):
        self.sock.close()


class Notify(unittest.TestCase):
    def setUp(self):
        self.d = Daemon()
        self.notify = NotifySocket(os.path.join(self.d.dir, "notify.sock"))
        env = dict(os.environ, NOTIFY_SOCKET=self.notify.path, WATCHDOG_USEC=str(WATCHDOG_USEC))
        self.log = open(self.d.log_path, "ab")
        self.proc = subprocess.Popen([PSFCAMD, "--config", self.d.config_path], env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT)
        self.notify.wait_for("READY=1", 30)

    def tearDown(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.log.close()
        self.notify.close()
        shutil.rmtree(self.d.dir, ignore_errors=True)

    def test_ready_after_the_socket_is_bound_then_watchdog_at_half_the_interval(self):
        self.assertTrue(os.path.exists(self.d.sock), "READY=1 came before the socket was bound")
        statuses = [line for _, line in self.notify.lines if line.startswith("STATUS=")]
        self.assertEqual(statuses[:1], ["STATUS=idle"], self.notify.lines)
        self.notify.pump(3.0)
        pings = self.notify.times("WATCHDOG=1")
        self.assertGreaterEqual(len(pings), 3, self.notify.lines)
        gaps = sorted(b - a for a, b in zip(pings, pings[1:]))
        # Half of WATCHDOG_USEC is 0.5 s; the bound is loose for a loaded machine, but a ping once a
        # second (the event loop's tick) or only at start would fall outside it.
        self.assertLess(gaps[len(gaps) // 2], 0.8, gaps)
        self.assertGreater(gaps[len(gaps) // 2], 0.3, gaps)

    def test_sigterm_sends_stopping_and_a_status_line(self):
        self.proc.send_signal(signal.SIGTERM)
        self.notify.wait_for("STOPPING=1", 20)
        self.assertEqual(self.proc.wait(timeout=30), 0)
        self.notify.pump(0.2)
        self.assertIn("STATUS=stopping: signal Terminated", [line for _, line in self.notify.lines])

    def test_a_fault_changes_the_status_line(self):
        with psfcam.Client(self.d.sock, timeout=10) as c:
            c.call("device.set", {"name": "camera", "settings": {"inject_fault": "disconnect"}})
        wait_until(lambda: any(line.startswith("STATUS=fault: camera") for line in self.notify.pump(0.2)), 10,
                   "a STATUS=fault line naming the camera")

    def test_a_hung_device_stops_the_pings_until_it_answers_again(self):
        self.notify.wait_for("WATCHDOG=1", 5)
        with psfcam.Client(self.d.sock, timeout=10) as c:
            c.call("device.set", {"name": "camera", "settings": {"inject_fault": "hang"}})
            hung_at = time.monotonic()
            # The monitor's heartbeat goes stale after 3 s; from then on no ping may arrive.
            wait_until(lambda: any(line.startswith("STATUS=watchdog withheld: the device monitor")
                                   for line in self.notify.pump(0.2)), 10, "STATUS=watchdog withheld")
            withheld_at = time.monotonic()
            self.notify.pump(2.0)
            late = [t for t in self.notify.times("WATCHDOG=1") if t > withheld_at]
            self.assertEqual(late, [], "pinged while a device was hung")
            self.assertGreater(withheld_at - hung_at, 2.5, "withheld before the heartbeat was stale")
            self.assertIsNone(self.proc.poll(), "a hung device is for systemd to restart, not a crash")
            c.call("device.set", {"name": "camera", "settings": {"inject_fault": "none"}})
            released_at = time.monotonic()
        self.notify.pump(2.0)
        self.assertTrue([t for t in self.notify.times("WATCHDOG=1") if t > released_at], "pings did not resume")


@unittest.skipUnless(shutil.which("systemd-socket-activate"), "systemd-socket-activate not installed")
class SocketActivation(unittest.TestCase):
    def test_psfcamd_serves_on_the_socket_it_inherits(self):
        d = Daemon()
        activated = os.path.join(d.dir, "activated.sock")
        log = open(d.log_path, "ab")
        proc = subprocess.Popen(["systemd-socket-activate", "-l", activated, PSFCAMD, "--config", d.config_path],
                                stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: os.path.exists(activated), 10, "systemd-socket-activate to bind")
            # The first connection starts psfcamd; it answers on the inherited socket.
            with psfcam.Client(activated, timeout=60) as c:
                status = c.call("system.status", timeout=60)
            self.assertEqual(status["state"], "idle")
            self.assertFalse(os.path.exists(d.sock), "psfcamd bound its own socket instead of the inherited one")
            proc.send_signal(signal.SIGTERM)
            self.assertEqual(proc.wait(timeout=30), 0, d.read_log())
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            log.close()
            shutil.rmtree(d.dir, ignore_errors=True)


if __name__ == "__main__":
    unittest.main()
