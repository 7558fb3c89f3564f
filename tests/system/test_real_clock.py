"""Sweeps through psfcamd on the simulated voice-coil rig with its camera on the host's clock
("clock": "real": pre-rendered pictures delivered and stamped in real time, a bounded pool of
buffers): what the daemon's counters and slot checks see when frames come late or are lost.
Nothing here asserts speed: each fault is injected, and each check holds on a loaded machine."""

import unittest

from daemon_fixture import Daemon, small_rig
from test_sync import SWEEP, capture, failed_reasons


def real_clock_rig(**camera):
    r = small_rig("sim-voicecoil")
    r["devices"]["camera"].update(dict({"clock": "real"}, **camera))
    return r


class RealClock(unittest.TestCase):
    def sweep(self, **camera):
        d = Daemon(rig=real_clock_rig(**camera)).start()
        try:
            with d.client() as c:
                plan = c.call("capture.plan", {"mode": "sweep", "params": SWEEP})
                cam = c.call("device.describe", {"name": "camera"})
            final, meta, warnings = capture(d, "sweep", SWEEP)
        finally:
            d.cleanup()
        self.assertEqual(cam["clock"], "real")
        self.assertEqual(final["state"], "done", final)
        return plan, final, meta, warnings

    def test_a_camera_stall_makes_every_frame_it_held_up_late(self):
        # The camera stalls 150 ms before delivering its fourth frame; the controller keeps
        # pulsing, so the frames exposed meanwhile reach the host late too, stamped when they
        # were queued (on the model clock only the stalled frame is late).
        plan, final, meta, warnings = self.sweep(faults={"stall_at_frame": 3, "stall_ms": 150})
        self.assertGreater(plan["frame_count"], 5, plan)
        self.assertGreaterEqual(meta["counters"]["late"], 2, meta["counters"])
        self.assertEqual(meta["status"], "incomplete", meta["status_reason"])
        self.assertGreaterEqual(sum("late" in r for r in failed_reasons(meta)), 2, failed_reasons(meta))
        self.assertIn("frame_late", warnings)

    def test_frames_the_camera_loses_after_its_last_delivered_one_are_counted_dropped(self):
        # Frame ids count the triggered exposures: the last slot's frame is lost in the camera,
        # so no later frame shows a gap; the camera's own counter does.
        d = Daemon(rig=real_clock_rig()).start()
        try:
            with d.client() as c:
                n = c.call("capture.plan", {"mode": "sweep", "params": SWEEP})["frame_count"]
        finally:
            d.cleanup()
        plan, final, meta, warnings = self.sweep(faults={"drop_frames": [n - 1, n]})
        self.assertEqual(plan["frame_count"], n)
        self.assertEqual(meta["counters"]["dropped"], 2, meta["counters"])
        self.assertEqual(meta["status"], "incomplete", meta["status_reason"])
        reasons = {s["slot"]: s["reasons"] for s in meta["slots"] if not s["ok"]}
        self.assertEqual(sorted(reasons), [n - 2, n - 1], reasons)
        for r in reasons.values():
            self.assertTrue(any(x.startswith("dropped") for x in r), r)
            self.assertFalse(any("missed trigger" in x for x in r), r)
        self.assertIn("frame_dropped", warnings)

    def test_a_frame_the_camera_loses_mid_sweep_is_a_drop_not_a_missed_trigger(self):
        plan, final, meta, warnings = self.sweep(faults={"drop_frames": [3]})
        self.assertEqual(meta["counters"]["dropped"], 1, meta["counters"])
        reasons = {s["slot"]: s["reasons"] for s in meta["slots"] if not s["ok"]}
        self.assertEqual(list(reasons), [2], reasons)
        self.assertTrue(any(x.startswith("dropped") for x in reasons[2]), reasons)
        self.assertFalse(any("missed trigger" in x for x in reasons[2]), reasons)

    def test_a_bad_clock_is_refused_naming_the_field(self):
        d = Daemon(rig=real_clock_rig(clock="wall"))
        try:
            with self.assertRaises(RuntimeError) as e:
                d.start()
            self.assertIn("devices.camera.clock", str(e.exception))
        finally:
            d.cleanup()


if __name__ == "__main__":
    unittest.main()
