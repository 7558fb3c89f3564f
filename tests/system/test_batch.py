"""`psfcam batch --local N` on simulated sessions: results and provenance beside each session, a
current result skipped, a failed task listed with its log and the only one run again."""

import json
import os
import shutil
import socket
import tempfile
import unittest

from batch_fixture import batch, provenance, simulate_sessions

SETS = ["--set", "method=dog"]


class LocalBatch(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.template = tempfile.mkdtemp(prefix="psfcam-batch-tmpl-")
        cls.template_sessions = simulate_sessions(cls.template, 2)

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.template, ignore_errors=True)

    def setUp(self):
        self.dir = tempfile.mkdtemp(prefix="psfcam-batch-")
        self.sessions = []
        for s in self.template_sessions:
            self.sessions.append(os.path.join(self.dir, os.path.basename(s)))
            shutil.copytree(s, self.sessions[-1])

    def tearDown(self):
        shutil.rmtree(self.dir, ignore_errors=True)

    def run_batch(self, *args, rc=0, json_output=False):
        r = batch(*args, cwd=self.dir, json_output=json_output)
        self.assertEqual(r.returncode, rc, r.stdout + r.stderr)
        return r

    def label(self):
        r = self.run_batch("status", *SETS, self.sessions[0], json_output=True)
        return json.loads(r.stdout[r.stdout.index("{"):])["label"]

    def test_each_session_gets_results_and_provenance(self):
        r = self.run_batch("--local", "2", *SETS, *self.sessions)
        self.assertIn("2 to run", r.stdout)
        label = self.label()
        self.assertTrue(label.startswith("set-"), label)
        for s in self.sessions:
            out = os.path.join(s, "reprocessed", label)
            for name in ("report.json", "allfocus.tif", "index.tif", "task.log"):
                self.assertTrue(os.path.isfile(os.path.join(out, name)), f"{out}/{name}")
            p = provenance(s, label)
            self.assertEqual(p["state"], "ok")
            self.assertEqual(p["set"], {"method": "dog"})
            self.assertEqual(p["host"], socket.gethostname())
            for key in ("psfcam_version", "started", "finished", "input", "command"):
                self.assertTrue(p.get(key), key)
            self.assertIn("process", p["command"])
            with open(os.path.join(out, "report.json")) as f:
                self.assertEqual(json.load(f)["method"], "dog")

    def test_a_preset_names_its_folder_and_is_recorded(self):
        self.run_batch("--local", "1", "--preset", "fast", self.sessions[0])
        out = os.path.join(self.sessions[0], "reprocessed", "fast")
        p = provenance(self.sessions[0], "fast")
        self.assertEqual(p["state"], "ok")
        self.assertEqual(p["preset"], "fast")
        self.assertEqual(p["set"], {"preset": "fast"})
        with open(os.path.join(out, "report.json")) as f:
            self.assertEqual(json.load(f)["parameters"]["preset"], "fast")
        # --preset and a --set preset= that disagree are refused by option.
        r = self.run_batch("--local", "1", "--preset", "best", "--set", "preset=fast", self.sessions[0], rc=2)
        self.assertIn("--set", r.stderr)

    def test_a_current_result_is_skipped(self):
        self.run_batch("--local", "2", *SETS, *self.sessions)
        label = self.label()
        before = [provenance(s, label)["finished"] for s in self.sessions]
        r = self.run_batch("--local", "2", *SETS, *self.sessions)
        self.assertIn("2 current, 0 queued or running, 0 to run", r.stdout)
        self.assertEqual([provenance(s, label)["finished"] for s in self.sessions], before)
        # Other parameters are another result folder, not a reason to redo this one.
        r = self.run_batch("--local", "1", "--set", "method=zhou", self.sessions[0])
        self.assertIn("1 to run", r.stdout)

    def test_a_changed_session_is_stale(self):
        self.run_batch("--local", "2", *SETS, *self.sessions)
        os.utime(os.path.join(self.sessions[0], "frames.tif"))
        r = self.run_batch("status", *SETS, *self.sessions)
        self.assertRegex(r.stdout, r"session-0 +stale .*the session changed")
        r = self.run_batch("--local", "2", *SETS, *self.sessions)
        self.assertIn("1 current, 0 queued or running, 1 to run", r.stdout)

    def test_a_failed_task_is_listed_with_its_log_and_alone_retried(self):
        frames = os.path.join(self.sessions[1], "frames.tif")
        good = frames + ".good"
        os.rename(frames, good)
        with open(frames, "wb") as f:
            f.write(b"not a tiff")
        r = self.run_batch("--local", "2", *SETS, *self.sessions, rc=1)
        self.assertIn("1 ok, 1 failed", r.stdout)
        label = self.label()
        r = self.run_batch("status", *SETS, *self.sessions)
        self.assertRegex(r.stdout, r"session-0 +ok ")
        log = os.path.join(self.sessions[1], "reprocessed", label, "task.log")
        self.assertRegex(r.stdout, r"session-1 +failed .*exit \d+, log " + log)
        with open(log) as f:
            self.assertIn("frames.tif", f.read())
        self.run_batch("collect", *SETS, *self.sessions, rc=1)

        os.replace(good, frames)
        ok_before = provenance(self.sessions[0], label)["finished"]
        r = self.run_batch("--local", "2", *SETS, *self.sessions)
        self.assertIn("retrying " + self.sessions[1] + " (failed", r.stdout)
        self.assertIn("1 current, 0 queued or running, 1 to run", r.stdout)
        self.assertEqual(provenance(self.sessions[0], label)["finished"], ok_before)
        r = self.run_batch("collect", *SETS, *self.sessions)
        rows = [line for line in r.stdout.splitlines() if line.startswith("session-")]
        self.assertEqual(len(rows), 2, r.stdout)
        for row in rows:
            self.assertRegex(row, r"^session-\d +ok +\d+ +dog ")

    def test_bad_requests_name_the_option(self):
        r = self.run_batch("--local", "1", "--preset", "fastest", *self.sessions, rc=2)
        self.assertIn("--preset", r.stderr)
        self.assertIn("fastest", r.stderr)
        r = self.run_batch("--local", "1", "--set", "=3", *self.sessions, rc=2)
        self.assertIn("--set", r.stderr)
        r = self.run_batch("--local", "1", self.dir, rc=2)
        self.assertIn("SESSION: " + self.dir + " is not a session folder", r.stderr)
        self.assertFalse(os.path.exists(os.path.join(self.dir, "reprocessed")))


if __name__ == "__main__":
    unittest.main()
