"""clients/python/examples/multi_rig_scan.py against two simulated rigs, one on its Unix socket and
one over TCP with a token: both capture at every step, and the documents name each rig's session."""

import json
import os
import socket
import subprocess
import sys
import unittest

from daemon_fixture import SOURCE, Daemon

EXAMPLE = os.path.join(SOURCE, "clients", "python", "examples", "multi_rig_scan.py")
TOKEN = "multi-rig-test-token-0123456789"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MultiRigExample(unittest.TestCase):
    def setUp(self):
        self.port = free_port()
        self.left = Daemon().start()
        self.right = Daemon(overrides={"tcp": {"enabled": True, "listen": f"127.0.0.1:{self.port}",
                                               "token": TOKEN}}).start()

    def tearDown(self):
        self.left.cleanup()
        self.right.cleanup()

    def run_example(self, *args, env_extra=None):
        env = dict(os.environ, **(env_extra or {}))
        return subprocess.run([sys.executable, EXAMPLE, "--rig", "left=" + self.left.sock,
                               "--rig", f"right=tcp:127.0.0.1:{self.port}", *args],
                              capture_output=True, text=True, timeout=600, env=env)

    def test_every_step_captures_on_every_rig(self):
        docs_path = os.path.join(self.left.dir, "scan.jsonl")
        r = self.run_example("--z-min", "0.4", "0.6", "--documents", docs_path,
                             env_extra={"PSFCAM_TOKEN_RIGHT": TOKEN})
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        with open(docs_path) as f:
            docs = [json.loads(line) for line in f]
        self.assertEqual([name for name, _ in docs], ["start", "descriptor", "event", "event", "stop"])
        self.assertEqual(docs[-1][1]["exit_status"], "success")
        for d, key in ((self.left, "left_session"), (self.right, "right_session")):
            sessions = [doc["data"][key] for name, doc in docs if name == "event"]
            self.assertEqual(len(set(sessions)), 2, sessions)
            z = []
            for s in sessions:
                with open(os.path.join(d.data, "sessions", s, "meta.json")) as f:
                    meta = json.load(f)
                self.assertEqual(meta["mode"], "sweep")
                z.append(meta["params"]["z_min_m"])
            self.assertEqual(z, [0.4, 0.6])

    def test_a_rig_without_its_token_fails_the_run_and_says_so(self):
        docs_path = os.path.join(self.left.dir, "scan.jsonl")
        r = self.run_example("--documents", docs_path, env_extra={"PSFCAM_TOKEN_RIGHT": "", "PSFCAM_TOKEN": ""})
        self.assertEqual(r.returncode, 1, r.stdout + r.stderr)
        self.assertIn("multi_rig_scan:", r.stderr)
        with open(docs_path) as f:
            docs = [json.loads(line) for line in f]
        self.assertEqual(docs[-1][0], "stop")
        self.assertEqual(docs[-1][1]["exit_status"], "fail")


if __name__ == "__main__":
    unittest.main()
