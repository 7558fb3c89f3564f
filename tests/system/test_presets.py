"""Pipeline presets from every place a user gives one: the rig profile's pipeline.preset, `preset`
in capture.start and pipeline.run, and `psfcam process --preset`. Each run's report names the
preset and carries its values; a name that is not a preset is refused by field before any work."""

import json
import os
import subprocess
import tempfile
import unittest

import psfcam
from batch_fixture import SIM_SETS
from daemon_fixture import PSFCAM, Daemon, small_rig


def sweep_report(c, job):
    final = c.wait_job(job, timeout=240)
    assert final["state"] == "done", final
    return final["result"]["pipeline"] if "pipeline" in final["result"] else final["result"]


class DaemonPresets(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rig = small_rig("sim-voicecoil", 160, 128)
        rig["pipeline"] = {"preset": "fast"}
        cls.d = Daemon(rig=rig).start()

    @classmethod
    def tearDownClass(cls):
        cls.d.stop()

    def test_the_rig_profiles_preset_then_the_requests_own(self):
        with self.d.client() as c:
            c.subscribe(["done"])
            # No preset in the request: the rig profile's (fast: the stages at half size).
            job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}})["job"]
            report = sweep_report(c, job)
            self.assertEqual(report["parameters"]["preset"], "fast")
            self.assertEqual(report["parameters"]["work_scale"], 2)
            self.assertIn("reduce", [s["name"] for s in report["stages"]])
            session = c.call("job.status", {"job": job})["session"]
            # The request's preset wins over the rig's; its params over the preset's values.
            job = c.call("pipeline.run", {"session": session, "preset": "best", "params": {"d": 9}})["job"]
            report = sweep_report(c, job)
            self.assertEqual(report["parameters"]["preset"], "best")
            self.assertEqual(report["parameters"]["work_scale"], 1)
            self.assertEqual(report["parameters"]["d"], 9)
            self.assertEqual(report["parameters"]["r"], 6)  # best's own value
            job = c.call("pipeline.run", {"session": session, "preset": "balanced"})["job"]
            self.assertEqual(sweep_report(c, job)["parameters"]["fill_refine"], 6.0)
            # Refused, by field, before a job exists.
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("pipeline.run", {"session": session, "preset": "fastest"})
            self.assertEqual(e.exception.name, "invalid_params")
            self.assertEqual(e.exception.data["field"], "params.preset")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("pipeline.run", {"session": session, "preset": "best", "params": {"preset": "fast"}})
            self.assertEqual(e.exception.data["field"], "params.params.preset")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.start", {"mode": "sweep", "preset": "quick"})
            self.assertEqual(e.exception.data["field"], "params.preset")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("pipeline.run", {"session": session, "params": {"preset": "quick"}})
            self.assertEqual(e.exception.data["field"], "params.params.preset")
            self.assertIn("known: fast, balanced, best", str(e.exception))

    def test_a_rig_profile_with_an_unknown_preset_does_not_start(self):
        rig = small_rig("sim-voicecoil", 160, 128)
        rig["pipeline"] = {"preset": "fastest"}
        d = Daemon(rig=rig)
        with self.assertRaises(Exception):
            d.start()
        with open(d.log_path) as f:
            self.assertIn("pipeline.preset", f.read())


class CliPresets(unittest.TestCase):
    def test_process_sweep_with_a_preset(self):
        with tempfile.TemporaryDirectory() as tmp:
            session = os.path.join(tmp, "s")
            subprocess.run([PSFCAM, "-q", "simulate", "staircase", "--mode", "sweep", "--out", session, *SIM_SETS],
                           check=True, capture_output=True, timeout=120)
            for preset in ("fast", "balanced", "best"):
                out = os.path.join(tmp, preset)
                r = subprocess.run([PSFCAM, "-q", "process", "sweep", "--input", session, "--out", out, "--preset",
                                    preset], capture_output=True, text=True, timeout=120)
                self.assertEqual(r.returncode, 0, r.stderr)
                with open(os.path.join(out, "report.json")) as f:
                    self.assertEqual(json.load(f)["parameters"]["preset"], preset)
            r = subprocess.run([PSFCAM, "-q", "process", "sweep", "--input", session, "--out", os.path.join(tmp, "x"),
                                "--preset", "fastest"], capture_output=True, text=True, timeout=60)
            self.assertEqual(r.returncode, 2)
            self.assertIn("--preset", r.stderr)
            self.assertFalse(os.path.exists(os.path.join(tmp, "x")))


if __name__ == "__main__":
    unittest.main()
