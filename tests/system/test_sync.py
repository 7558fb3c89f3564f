"""Capture synchronisation through psfcamd on the simulated rigs: the sync strategy each session
records, per-slot verification, injected faults under both overflow policies, and the default
coded pair. The mock devices have simulated wiring with realistic latencies (config/rigs/*.json)."""

import copy
import unittest

import psfcam
from daemon_fixture import Daemon, DaemonTestCase, small_rig

# A short sweep keeps each capture well under a second of frames: 1.0 m to infinity.
SWEEP = {"z_min_m": 1.0, "frame_rate_hz": 60}


def capture(d, mode, params, overflow="drop"):
    """Runs a capture and returns (job status, meta.json or None, warning codes)."""
    warnings = []
    with d.client() as c:
        c.subscribe(["warning", "done"])
        job = c.call("capture.start", {"mode": mode, "params": params, "process": False, "overflow": overflow})["job"]
        final = c.wait_job(job, timeout=120, on_event=lambda ev: warnings.append(ev["params"].get("code")))
        meta = c.call("session.describe", {"session": final["session"]})["meta"] if final.get("session") else None
    return final, meta, warnings


def failed_reasons(meta):
    return [r for s in meta["slots"] if not s["ok"] for r in s["reasons"]]


class Strategies(DaemonTestCase):
    """One daemon on the voice-coil rig; each sweep picks its strategy with params.sync."""

    def check_complete_sweep(self, strategy):
        final, meta, warnings = capture(self.d, "sweep", dict(SWEEP, sync=strategy))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["strategy"], strategy)
        self.assertEqual(meta["status"], "complete", meta["status_reason"])
        self.assertEqual(len(meta["slots"]), meta["plan"]["frame_count"])
        self.assertTrue(all(s["ok"] for s in meta["slots"]), failed_reasons(meta))
        for s in meta["slots"]:
            self.assertLessEqual(s["exposure_start_ns"], s["exposure_end_ns"])
            self.assertIsNotNone(s["position_mm"]["mid"])
        return meta, warnings

    def test_controller_master_is_the_voice_coil_rigs_default_and_pulses_once_per_slot(self):
        final, meta, _ = capture(self.d, "sweep", SWEEP)
        self.assertEqual(meta["sync"]["strategy"], "controller_master")
        self.assertEqual(meta["status"], "complete", meta["status_reason"])
        self.assertEqual(meta["sync"]["pulses"], meta["plan"]["frame_count"])
        # The controller pulses at the planned positions: the median mid-exposure position within
        # 0.1 step of the plan (what is measured is the readback, 0.2 um noise against ~7 um steps,
        # polled every 2 ms by a thread that a loaded machine delays).
        self.assertLess(meta["sync"]["deviation_steps"]["p50"], 0.1, meta["sync"])

    def test_camera_master(self):
        meta, _ = self.check_complete_sweep("camera_master")
        self.assertGreaterEqual(meta["sync"]["strobe_edges"], meta["plan"]["frame_count"])
        self.assertLess(meta["sync"]["deviation_steps"]["p50"], 0.15, meta["sync"])

    def test_host_trigger_reports_its_jitter(self):
        # The host's trigger thread is late by milliseconds when the machine is loaded (no
        # SCHED_FIFO for tests): what must hold is that every trigger is accounted for and the
        # session's status matches its per-slot check.
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="host_trigger"))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["strategy"], "host_trigger")
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        jitter = meta["sync"]["trigger_jitter_us"]
        self.assertEqual(jitter["count"], meta["plan"]["frame_count"])
        self.assertIn("sched_fifo", meta["sync"]["realtime"])

    def test_free_run_warns_that_timing_is_estimated(self):
        # Placed on a clock fitted to arrivals: whether the slots pass depends on how evenly the
        # frames arrive (the simulated camera renders on this machine's busy cores); the session's
        # status must follow its slot check, and it must say its timing is estimated.
        final, meta, warnings = capture(self.d, "sweep", dict(SWEEP, sync="free_run"))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        self.assertEqual(meta["sync"]["timing"], "estimated")
        self.assertIn("timing_estimated", warnings)

    def test_an_unknown_strategy_is_refused_by_name(self):
        with self.d.client() as c:
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.start", {"mode": "sweep", "params": {"sync": "telepathy"}})
            self.assertEqual(e.exception.data["field"], "params.params.sync")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.start", {"mode": "sweep", "params": {"trigger": "external"}})
            self.assertEqual(e.exception.data["field"], "params.params.trigger")


def faulty(devices_patch, rig="sim-voicecoil"):
    r = small_rig(rig)
    for dev, patch in devices_patch.items():
        r["devices"][dev].update(copy.deepcopy(patch))
    return r


class InjectedFaults(unittest.TestCase):
    """Each fault makes the session incomplete (overflow=drop) naming the slot, or fails the run."""

    def run_fault(self, patch, word, strategy="controller_master"):
        d = Daemon(rig=faulty(patch)).start()
        try:
            final, meta, _ = capture(d, "sweep", dict(SWEEP, sync=strategy))
            self.assertEqual(final["state"], "done", final)
            self.assertEqual(meta["status"], "incomplete", meta["status_reason"])
            self.assertTrue(any(word in r for r in failed_reasons(meta)), failed_reasons(meta))
            self.assertIn(word, meta["status_reason"])
            final, meta, _ = capture(d, "sweep", dict(SWEEP, sync=strategy), overflow="fail")
            self.assertEqual(final["state"], "failed", final)
            self.assertEqual(final["error"]["data"]["limit"], "overflow", final["error"])
            self.assertIn(meta["status"], ("incomplete", "failed"))
            self.assertTrue(meta["slots"], meta)
        finally:
            d.cleanup()

    def test_a_dropped_frame(self):
        # Frame ids count every exposure of the stream: ids 4 and 5 are inside the sweep.
        self.run_fault({"camera": {"faults": {"drop_frames": [4]}}}, "missing")

    def test_a_duplicate_frame(self):
        self.run_fault({"camera": {"faults": {"duplicate_frames": [3]}}}, "duplicate")

    def test_a_missed_trigger(self):
        self.run_fault({"camera": {"faults": {"miss_triggers": [3]}}}, "missed trigger")

    def test_a_late_frame(self):
        self.run_fault({"camera": {"faults": {"stall_at_frame": 3, "stall_ms": 150}}}, "late")

    def test_actuator_lag_shows_as_off_plan_when_the_host_times_the_exposures(self):
        self.run_fault({"focus": {"faults": {"lag_ms": 6}}}, "off plan", strategy="host_trigger")

    def test_actuator_lag_does_not_matter_when_the_controller_pulses_at_positions(self):
        d = Daemon(rig=faulty({"focus": {"faults": {"lag_ms": 6}}})).start()
        try:
            final, meta, _ = capture(d, "sweep", SWEEP)
            self.assertEqual(meta["status"], "complete", meta["status_reason"])
        finally:
            d.cleanup()


class Wiring(unittest.TestCase):
    def test_camera_master_without_the_strobe_wired_fails_with_a_clear_error(self):
        rig = small_rig("sim-voicecoil")
        del rig["devices"]["trigger"]["wiring"]["camera_strobe"]
        d = Daemon(rig=rig).start()
        try:
            final, meta, _ = capture(d, "sweep", dict(SWEEP, sync="camera_master"))
            self.assertEqual(final["state"], "failed", final)
            self.assertIn("strobe edge", final["error"]["message"])
            self.assertEqual(final["error"]["data"]["kind"], "no_strobe")
            self.assertEqual(meta["sync"]["strategy"], "camera_master")
        finally:
            d.cleanup()

    def test_a_camera_clock_with_its_own_offset_and_drift_is_mapped(self):
        rig = small_rig("sim-voicecoil")
        rig["devices"]["camera"].update({"sensor_clock_offset_ms": -4000.0, "sensor_clock_drift_ppm": 80.0})
        d = Daemon(rig=rig).start()
        try:
            for strategy in ("controller_master", "camera_master"):
                final, meta, _ = capture(d, "sweep", dict(SWEEP, sync=strategy))
                self.assertEqual(meta["status"], "complete", (strategy, meta["status_reason"]))
            # The matched-edge map finds the camera 4 s ahead of the host (host − camera = +4 s).
            final, meta, _ = capture(d, "sweep", SWEEP)
            self.assertAlmostEqual(meta["sync"]["clock_map"]["offset_ns"] / 1e9, 4.0, delta=0.05)
        finally:
            d.cleanup()


class CodedPair(unittest.TestCase):
    def test_the_default_coded_pair_shows_the_banks_optimised_pair(self):
        d = Daemon(rig="sim-lcos").start()
        try:
            final, meta, warnings = capture(d, "coded_pair", {"exposure_us": 2000})
            self.assertEqual(final["state"], "done", final)
            self.assertNotIn("pattern_fallback", warnings)
            self.assertEqual((meta["apertures"]["A"]["id"], meta["apertures"]["B"]["id"]), ("pair-A", "pair-B"))
            self.assertEqual(meta["status"], "complete", meta["status_reason"])
            self.assertEqual([s["pattern"] for s in meta["slots"]], ["A", "B"])
            self.assertEqual(meta["sync"]["strategy"], "host_trigger")
            # Each exposure was triggered after its pattern was stable plus the rig's settle time.
            for f in meta["frames"]:
                self.assertGreaterEqual(f["exposure_start_ns"], f["pattern_ready_ns"])
        finally:
            d.cleanup()


if __name__ == "__main__":
    unittest.main()
