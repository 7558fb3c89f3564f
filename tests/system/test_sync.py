"""Capture synchronisation through psfcamd on the simulated rigs: the sync strategy each session
records, per-slot verification, injected faults under both overflow policies, and the default
coded pair. The mock devices have simulated wiring with realistic latencies (config/rigs/*.json)."""

import copy
import subprocess
import unittest

import psfcam
from daemon_fixture import Daemon, DaemonTestCase, page_means, small_rig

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
        self.last_final = final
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
    def test_a_camera_without_a_software_trigger_streams_and_each_exposure_follows_its_pattern(self):
        # A libcamera sensor has no trigger: the simulated camera here is made the same. Each
        # exposure is the first frame that started a period after its pattern was ready; the
        # simulated camera renders every frame through the pattern the LCoS showed at its start,
        # so a frame taken too early would show the other pattern's brightness.
        rig = small_rig("sim-lcos")
        rig["devices"]["camera"]["software_trigger"] = False
        d = Daemon(rig=rig).start()
        try:
            with d.client() as c:
                self.assertNotIn("software_trigger", c.call("device.describe", {"name": "camera"})["capabilities"])
            final, meta, warnings = capture(d, "coded_pair", {"exposure_us": 2000, "pattern_a": "circular",
                                                              "pattern_b": "pair-A"})
            self.assertEqual(final["state"], "done", final)
            self.assertEqual(meta["status"], "complete", meta["status_reason"])
            self.assertEqual(meta["sync"]["strategy"], "free_run")
            self.assertEqual(meta["sync"]["timing"], "estimated")
            self.assertIn("timing_estimated", warnings)
            self.assertEqual([s["pattern"] for s in meta["slots"]], ["A", "B"])
            self.assertEqual([f["aperture_pattern"] for f in meta["frames"]], ["A", "B"])
            for f in meta["frames"]:
                self.assertGreater(f["exposure_start_ns"], f["pattern_ready_ns"])
            a, b = page_means(f"{d.data}/sessions/{final['session']}/frames.tif")
            self.assertLess(b, 0.6 * a, (a, b))  # pair-A passes well under the open disc's light
        finally:
            d.cleanup()


def gpiod_rig(**sync):
    """The voice-coil test rig with its trigger lines on the gpiod backend, whose GPIO chip is
    simulated on the mock camera's wiring (drivers/src/sim_gpio_chip.hpp): the gpiod driver requests
    lines, pulses and waits for kernel-stamped edges as on a board."""
    r = small_rig("sim-voicecoil")
    r["devices"]["trigger"] = {
        "backend": "gpiod", "chip": "sim",
        "lines": [{"name": "exposure", "offset": 5, "output": True}, {"name": "strobe", "offset": 6, "output": False},
                  {"name": "camera_trigger", "offset": 17, "output": True},
                  {"name": "camera_strobe", "offset": 27, "output": False}],
        "sim_wiring": {"camera_trigger": 17, "camera_strobe": 27, "trigger_latency_us": 2, "strobe_latency_us": 3},
        "latency_probe": {"output": "exposure", "input": "strobe", "pulses": 8, "period_ms": 5, "width_us": 100}}
    r["sync"].update(sync)
    return r


class GpiodLines(unittest.TestCase):
    """Sweeps timed through the gpiod backend's own code, its chip simulated on the rig's wiring."""

    @classmethod
    def setUpClass(cls):
        cls.d = Daemon(rig=gpiod_rig(host_trigger_via="line")).start()

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def test_the_trigger_is_the_gpiod_backend_and_its_latency_probe_answers(self):
        with self.d.client() as c:
            t = c.call("device.describe", {"name": "trigger"})
            self.assertEqual(t["backend"], "gpiod")
            self.assertTrue(t["connected"], t)
        # The probe runs with each capture: exposure looped back to strobe after the chip's 35 us.
        capture(self.d, "sweep", dict(SWEEP, sync="camera_master"))
        with self.d.client() as c:
            lat = c.call("system.status")["trigger_latency"]
        self.assertTrue(lat["measured"], lat)
        self.assertEqual(lat["observed"], lat["pulses"], lat)
        # The driver stamps a pulse halfway through setting the line and the chip stamps the edge
        # inside it, so a delayed call moves a reading by up to half its length either way.
        self.assertGreater(lat["min_us"], 0.0, lat)
        self.assertGreater(lat["mean_us"], 20.0, lat)
        self.assertLess(lat["mean_us"], 35.0 + 1000.0, lat)

    def test_camera_master_matches_every_frame_to_a_kernel_stamped_strobe_edge(self):
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="camera_master"))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["strategy"], "camera_master")
        self.assertEqual(meta["status"], "complete", meta["status_reason"])
        self.assertGreaterEqual(meta["sync"]["strobe_edges"], meta["plan"]["frame_count"])
        self.assertLess(meta["sync"]["deviation_steps"]["p50"], 0.15, meta["sync"])
        with self.d.client() as c:
            self.assertGreaterEqual(c.call("device.describe", {"name": "trigger"})["counters"]["edges"],
                                    meta["plan"]["frame_count"])

    def test_host_trigger_pulses_the_camera_line_once_per_slot(self):
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="host_trigger"))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["trigger"], "line camera_trigger -> camera Line0")
        self.assertEqual(meta["sync"]["triggers_fired"], meta["plan"]["frame_count"])
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        with self.d.client() as c:
            pulses = c.call("device.describe", {"name": "trigger"})["counters"]["pulses"]
        self.assertGreaterEqual(pulses, meta["plan"]["frame_count"])

    def test_controller_master_is_refused_by_a_gpio_chip_with_the_reason(self):
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="controller_master"))
        self.assertEqual(final["state"], "failed", final)
        self.assertIn("controller_master", final["error"]["message"], final)


def usb_rig(**sync):
    """The voice-coil test rig with focus, aperture and trigger lines on one USB rig controller
    board, simulated on the mock camera's wiring (drivers/src/sim_usb_board.hpp): the USB driver
    frames, checks and answers requests, maps the board's clock and queues its edge events as with
    a board. The mock camera renders focus from a mock actuator, so its frames do not refocus here."""
    r = small_rig("sim-voicecoil")
    board = {"backend": "usb", "transport": "sim", "serial": "SIM01"}
    r["devices"]["focus"] = dict(board, max_mm=0.5, max_speed_mm_s=20.0, max_accel_mm_s2=2000.0, latency_ms=1.0,
                                 park_mm=0.0)
    r["devices"]["aperture"] = dict(board, switch_latency_ms=5, max_rate_hz=100)
    r["devices"]["trigger"] = dict(
        board,
        lines=[{"name": "exposure", "index": 0, "output": True}, {"name": "strobe", "index": 2, "output": False},
               {"name": "camera_trigger", "index": 3, "output": True},
               {"name": "camera_strobe", "index": 4, "output": False}],
        sim_wiring={"camera_trigger": 3, "camera_strobe": 4, "trigger_latency_us": 2, "strobe_latency_us": 3,
                    "loopback": [[0, 2]]},
        sim_board={"max_mm": 0.5, "max_speed_mm_s": 20.0, "max_accel_mm_s2": 2000.0, "latency_ms": 1.0,
                   "switch_us": 5000, "uptime_s": 7.5},
        latency_probe={"output": "exposure", "input": "strobe", "pulses": 8, "period_ms": 5, "width_us": 100})
    r["sync"].update(sync)
    return r


class UsbRig(unittest.TestCase):
    """Sweeps and a coded pair through the USB backend's own code, its board simulated on the rig's
    wiring."""

    @classmethod
    def setUpClass(cls):
        cls.d = Daemon(rig=usb_rig(host_trigger_via="line")).start()

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def test_the_three_devices_are_one_connected_usb_board(self):
        with self.d.client() as c:
            for name in ("focus", "aperture", "trigger"):
                dev = c.call("device.describe", {"name": name})
                self.assertEqual(dev["backend"], "usb", dev)
                self.assertTrue(dev["connected"], dev)
                self.assertEqual(dev["endpoint"], "simulated USB rig controller (mock camera wiring)", dev)
            focus = c.call("device.describe", {"name": "focus"})
            self.assertEqual(focus["limits"]["max_mm"], 0.5, focus)  # the travel the board reported
            self.assertEqual(c.call("device.describe", {"name": "aperture"})["limits"]["slots"], 16)
            # One link: every device counts the requests of all three.
            link = c.call("device.describe", {"name": "trigger"})["counters"]["link"]
            self.assertGreater(link["requests"], 0, link)
            self.assertEqual(link["crc_errors"], 0, link)

    def test_the_latency_probe_loops_the_boards_output_to_its_input(self):
        capture(self.d, "sweep", dict(SWEEP, sync="camera_master"))
        with self.d.client() as c:
            lat = c.call("system.status")["trigger_latency"]
        self.assertTrue(lat["measured"], lat)
        # Each pulse has 5 ms for its edge; a host stall (this machine is shared) may cost one.
        self.assertGreaterEqual(lat["observed"], lat["pulses"] - 1, lat)
        # Pulse and edge are both stamped on the board's clock: the loopback's 35 us, to its
        # microsecond ticks, whatever the host's scheduling.
        self.assertAlmostEqual(lat["min_us"], 35.0, delta=1.01, msg=lat)
        self.assertAlmostEqual(lat["max_us"], 35.0, delta=1.01, msg=lat)

    def test_camera_master_matches_every_frame_to_a_board_stamped_strobe_edge(self):
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="camera_master"))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["strategy"], "camera_master")
        self.assertGreaterEqual(meta["sync"]["strobe_edges"], meta["plan"]["frame_count"])
        self.assertEqual(meta["sync"]["unmatched_frames"], 0, meta["sync"])
        # The slots are checked against the coil's readback, polled over the simulated link: on a
        # quiet machine p50 is under 0.1 step, beside a parallel test run up to 0.2 (the readbacks
        # lag). Each frame is in its own slot (under half a step), and the session's status
        # follows its slot check.
        self.assertLess(meta["sync"]["deviation_steps"]["p50"], 0.5, meta["sync"])
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        with self.d.client() as c:
            t = c.call("device.describe", {"name": "trigger"})
        self.assertGreaterEqual(t["counters"]["edges"], meta["plan"]["frame_count"])
        self.assertGreaterEqual(t["counters"]["link"]["events"], meta["plan"]["frame_count"])

    def test_host_trigger_pulses_the_camera_line_once_per_slot(self):
        with self.d.client() as c:
            before = c.call("device.describe", {"name": "trigger"})["counters"]["pulses"]
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="host_trigger"))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["trigger"], "line camera_trigger -> camera Line0")
        self.assertEqual(meta["sync"]["triggers_fired"], meta["plan"]["frame_count"])
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        self.assertTrue(any(s["ok"] for s in meta["slots"]), failed_reasons(meta))  # the pulses reach the camera
        with self.d.client() as c:
            pulses = c.call("device.describe", {"name": "trigger"})["counters"]["pulses"]
        # One per slot, and the latency probe's that runs with each capture.
        self.assertEqual(pulses - before, meta["plan"]["frame_count"] + 8)

    def test_a_coded_pair_shows_its_patterns_on_the_boards_lcos(self):
        with self.d.client() as c:
            before = c.call("device.describe", {"name": "aperture"})["counters"]
        final, meta, _ = capture(self.d, "coded_pair", {"exposure_us": 2000})
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["status"], "complete", meta["status_reason"])
        self.assertEqual([s["pattern"] for s in meta["slots"]], ["A", "B"])
        for f in meta["frames"]:
            self.assertGreaterEqual(f["exposure_start_ns"], f["pattern_ready_ns"])
        with self.d.client() as c:
            after = c.call("device.describe", {"name": "aperture"})
        # Both patterns went over the link (chunks and a committed CRC each) and were selected.
        self.assertGreaterEqual(after["counters"]["uploads"] - before["uploads"], 2, after)
        self.assertGreaterEqual(after["counters"]["selects"] - before["selects"], 2, after)
        self.assertGreaterEqual(after["counters"]["link"]["requests"] - before["link"]["requests"],
                                2 * (128 * 128 // 512 + 2), after)

    def test_controller_master_is_refused_by_the_board_with_the_reason(self):
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="controller_master"))
        self.assertEqual(final["state"], "failed", final)
        self.assertIn("controller_master", final["error"]["message"], final)
        self.assertIn("'usb' cannot", final["error"]["message"], final)
        with self.d.client() as c:
            self.assertEqual(c.call("system.status")["state"], "idle")


def libcamera_rig(faults=None, **sync):
    """The voice-coil test rig with its camera and focus on the libcamera backend, whose sensor
    pipeline is simulated on the mock world (drivers/src/sim_libcamera_session.hpp): the libcamera
    driver queues requests with per-request controls, reads SensorTimestamp, sequence numbers and
    the applied controls from the metadata, and unpacks CSI-2 packed raw buffers as on a board,
    while the rig simulator renders each frame through the LensPosition its request set. The VCM
    (0..10 dioptres, 0.05 mm each) is the sweep's actuator; the sensor's exposure-active output is
    wired to an input of a simulated gpiod chip. No trigger input: free_run and camera_master."""
    r = small_rig("sim-voicecoil")
    sensor = {"model": "simulated imx (libcamera)", "width": r["optics"]["width"], "height": r["optics"]["height"],
              "pixel_formats": ["SRGGB10_CSI2P", "SRGGB12_CSI2P"], "max_frame_rate_hz": 120,
              "min_exposure_us": 20, "max_exposure_us": 500000, "max_gain": 16, "max_dioptre": 10,
              "buffers": 4, "control_latency_frames": {"exposure": 2, "gain": 1, "lens": 1},
              "faults": faults or {}}
    r["devices"]["camera"] = {"backend": "libcamera", "session": "sim", "id": "sim-imx", "role": "raw",
                              "sim_sensor": sensor}
    r["devices"]["focus"] = {"backend": "libcamera", "camera_id": "sim-imx", "mm_per_dioptre": 0.05,
                             "min_dioptre": 0.0, "max_dioptre": 10.0, "max_speed_dioptre_s": 400.0}
    r["devices"]["trigger"] = {
        "backend": "gpiod", "chip": "sim",
        "lines": [{"name": "camera_trigger", "offset": 17, "output": True},
                  {"name": "camera_strobe", "offset": 27, "output": False}],
        "sim_wiring": {"camera_strobe": 27, "strobe_latency_us": 3}}
    r["sync"].update({"strategy": "free_run"}, **sync)
    r["scene"]["depth_m"] = PLANE_M  # inside a sweep from 1 m: one frame of it in focus
    return r


PLANE_M = 1.5


def page_sharpness(path):
    """Mean absolute horizontal step of each page of a multi-page TIFF, binned 2x2 against the
    sensor noise (Debian's python3-tifffile in a subprocess, as page_means)."""
    code = ("import sys, tifffile\n"
            "with tifffile.TiffFile(sys.argv[1]) as t:\n"
            "    for p in t.pages:\n"
            "        a = p.asarray().astype('float64'); h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2\n"
            "        b = a[:h, :w].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))\n"
            "        print(repr(float(abs(b[:, 1:] - b[:, :-1]).mean())))\n")
    r = subprocess.run(["/usr/bin/python3", "-c", code, path], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return [float(x) for x in r.stdout.split()]


class LibcameraRig(unittest.TestCase):
    """Sweeps and a coded pair through the libcamera backend's own code (requests, metadata,
    control latency, the VCM as a per-request ramp), its sensor pipeline simulated on the rig."""

    @classmethod
    def setUpClass(cls):
        cls.d = Daemon(rig=libcamera_rig()).start()

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def check_sweep_on_plan(self, strategy):
        final, meta, warnings = capture(self.d, "sweep", dict(SWEEP, sync=strategy))
        self.last_final = final
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["sync"]["strategy"], strategy)
        self.assertEqual(len(meta["slots"]), meta["plan"]["frame_count"])
        # Each slot's mid-exposure position (the LensPosition its frame's metadata reported) is its
        # planned one but for the ramp command's lateness, which the session records: the host
        # sends the move at a planned instant of the sensor's frame clock, and a late one shifts
        # every slot alike, by its lateness in frame periods (on later positions: this sweep runs
        # down the travel).
        self.assertTrue(all("deviation_steps" in s for s in meta["slots"]), failed_reasons(meta))
        late_steps = meta["sync"]["trigger_jitter_us"]["max"] * 1e-6 * SWEEP["frame_rate_hz"]
        for s in meta["slots"]:
            self.assertLess(abs(s["deviation_steps"] - late_steps), 0.1, (s, late_steps))
        # Sent on time (well under the tolerance of a quarter step), every slot passes; a machine
        # loaded enough to send it later fails the slots it shifted, which the status follows.
        if late_steps < 0.1:
            self.assertEqual(meta["status"], "complete", meta["status_reason"])
            self.assertTrue(all(s["ok"] for s in meta["slots"]), failed_reasons(meta))
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        # One frame per slot, in sequence: the driver's frame ids are the sensor's sequence numbers.
        seqs = [s["sequence"] for s in meta["slots"]]
        self.assertEqual(seqs, list(range(seqs[0], seqs[0] + len(seqs))), seqs)
        return meta, warnings

    def test_the_camera_and_focus_are_the_libcamera_backend_on_the_simulated_sensor(self):
        with self.d.client() as c:
            cam = c.call("device.describe", {"name": "camera"})
            focus = c.call("device.describe", {"name": "focus"})
        self.assertEqual(cam["backend"], "libcamera", cam)
        self.assertEqual(cam["model"], "simulated imx (libcamera)", cam)
        self.assertTrue(cam["connected"], cam)
        self.assertNotIn("software_trigger", cam["capabilities"])
        self.assertEqual(focus["backend"], "libcamera", focus)
        self.assertAlmostEqual(focus["limits"]["max_mm"], 0.5, msg=focus)  # 10 dioptres x 0.05 mm

    def test_a_free_run_sweep_through_the_vcm_follows_the_plan(self):
        meta, warnings = self.check_sweep_on_plan("free_run")
        self.assertEqual(meta["sync"]["timing"], "estimated")
        self.assertIn("timing_estimated", warnings)
        with self.d.client() as c:
            cam = c.call("device.describe", {"name": "camera"})
        # The 12-bit packed format was negotiated (and unpacked), and the lens latency the sensor
        # has was measured from the metadata of the sweep's frames.
        self.assertEqual(cam["stream"]["pixel_format"], "SRGGB12_CSI2P", cam)
        self.assertEqual(cam["control_latency_frames"]["lens"], 1, cam)
        self.assertGreater(cam["control_latency_frames"]["measured_changes"], 0, cam)
        self.assertEqual(cam["counters"]["failed_requests"], 0, cam)
        # The frames were rendered through the lens where each request put it: the sharpest is the
        # one focused nearest the scene's plane.
        final = self.last_final
        sharp = page_sharpness(f"{self.d.data}/sessions/{final['session']}/frames.tif")
        focus = [abs(f["focus_distance_m"] - PLANE_M) for f in meta["frames"]]
        self.assertEqual(sharp.index(max(sharp)), focus.index(min(focus)), (sharp, focus))
        self.assertGreater(max(sharp), 1.5 * min(sharp), sharp)

    def test_a_camera_master_sweep_matches_every_frame_to_a_strobe_edge_of_the_sensor(self):
        meta, _ = self.check_sweep_on_plan("camera_master")
        self.assertEqual(meta["sync"]["timing"], "measured")
        self.assertGreaterEqual(meta["sync"]["strobe_edges"], meta["plan"]["frame_count"])
        self.assertEqual(meta["sync"]["unmatched_frames"], 0, meta["sync"])
        # Each frame is placed on its strobe edge (the kernel's stamp less the wiring's 3 us): the
        # sensor's exposure start, which its SensorTimestamp (CLOCK_MONOTONIC) also says.
        for f in meta["frames"]:
            self.assertLess(abs(f["exposure_start_ns"] - f["sensor_timestamp_ns"]), 2000, f)
        with self.d.client() as c:
            self.assertGreaterEqual(c.call("device.describe", {"name": "trigger"})["counters"]["edges"],
                                    meta["plan"]["frame_count"])

    def test_an_exposure_change_shows_after_the_sensors_two_frame_latency(self):
        # The sensor keeps its exposure between streams; a second sweep asks another one, and the
        # driver measures from the metadata after how many frames it shows.
        for exposure_us in (4000, 3000):
            final, meta, _ = capture(self.d, "sweep", dict(SWEEP, sync="free_run", exposure_us=exposure_us))
            self.assertEqual(final["state"], "done", final)
        with self.d.client() as c:
            lat = c.call("device.describe", {"name": "camera"})["control_latency_frames"]
        self.assertEqual(lat["exposure"], 2, lat)
        self.assertEqual(lat["lens"], 1, lat)
        # Every frame of the session reports the exposure it got: the one asked.
        self.assertTrue(all(f["exposure_us"] == 3000 for f in meta["frames"]), meta["frames"][:3])

    def test_a_coded_pair_streams_and_each_exposure_follows_its_pattern(self):
        # No software trigger: each exposure is the first streamed frame placed a period after its
        # pattern was ready (daemon/src/pair_capture.cpp); the simulated sensor renders through the
        # pattern the LCoS showed at each exposure start.
        final, meta, warnings = capture(self.d, "coded_pair", {"exposure_us": 2000, "pattern_a": "circular",
                                                               "pattern_b": "pair-A"})
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["status"], "complete", meta["status_reason"])
        self.assertEqual(meta["sync"]["strategy"], "free_run")
        self.assertIn("timing_estimated", warnings)
        self.assertEqual([s["pattern"] for s in meta["slots"]], ["A", "B"])
        self.assertEqual([f["aperture_pattern"] for f in meta["frames"]], ["A", "B"])
        for f in meta["frames"]:
            self.assertGreater(f["exposure_start_ns"], f["pattern_ready_ns"])
        a, b = page_means(f"{self.d.data}/sessions/{final['session']}/frames.tif")
        self.assertLess(b, 0.6 * a, (a, b))  # pair-A passes well under the open disc's light

    def test_host_trigger_and_controller_master_are_refused_for_a_sensor_without_a_trigger_input(self):
        # The libcamera driver refuses a triggered stream, naming its setting.
        final, _, _ = capture(self.d, "sweep", dict(SWEEP, sync="host_trigger"))
        self.assertEqual(final["state"], "failed", final)
        self.assertEqual((final["error"]["data"]["device"], final["error"]["data"]["field"]), ("camera", "trigger"))
        self.assertIn("libcamera streams free-running only", final["error"]["message"])
        # No rig controller pulses at the VCM's positions.
        final, _, _ = capture(self.d, "sweep", dict(SWEEP, sync="controller_master"))
        self.assertEqual(final["state"], "failed", final)
        self.assertIn("controller_master", final["error"]["message"], final)
        with self.d.client() as c:
            self.assertEqual(c.call("system.status")["state"], "idle")

    def test_sequence_gaps_leave_their_slots_missing(self):
        # The sensor loses exposures before a buffer: every third from sequence 16, so that some
        # fall inside the sweep wherever it starts (its first slot is sequence 14 to 17 or so,
        # after the eight frames at rest free_run fits its clock on and the lens's six frames of
        # latency, later on a loaded machine).
        drops = list(range(16, 40, 3))
        d = Daemon(rig=libcamera_rig(faults={"drop_sequences": drops})).start()
        try:
            final, meta, _ = capture(d, "sweep", dict(SWEEP, sync="free_run"))
            self.assertEqual(final["state"], "done", final)
            self.assertEqual(meta["status"], "incomplete", meta["status_reason"])
            slots = meta["slots"]
            missing = [s["slot"] for s in slots if s["reasons"][:1] == ["missing: no frame was exposed for this slot"]]
            self.assertTrue(missing, failed_reasons(meta))
            self.assertIn(f"slot {missing[0]} missing", meta["status_reason"])
            # Each missing slot between two filled ones is a lost sequence number between theirs.
            for i in missing:
                if 0 < i < len(slots) - 1 and "sequence" in slots[i - 1] and "sequence" in slots[i + 1]:
                    self.assertEqual(slots[i + 1]["sequence"] - slots[i - 1]["sequence"], 2, slots)
                    self.assertIn(slots[i - 1]["sequence"] + 1, drops, slots)
            self.assertFalse(set(s.get("sequence") for s in slots) & set(drops), slots)
            # The frames of the requests in flight at a loss are exposed a period later than their
            # lenses were aimed at (a control goes with a request, not a sensor instant), so the
            # slots after a loss may show off plan; a lost sequence's slot also says the camera
            # dropped it; nothing else fails.
            self.assertTrue(all(r.startswith(("missing", "dropped", "off plan")) for r in failed_reasons(meta)),
                            failed_reasons(meta))
            with d.client() as c:
                self.assertGreaterEqual(c.call("device.describe", {"name": "camera"})["counters"]["dropped"],
                                        len(missing))
        finally:
            d.cleanup()


# A coded sweep on the voice-coil test rig: its mock LCoS switches in 5 ms at up to 100 Hz, so at
# 50 fps an 8 ms exposure leaves 12 ms between exposures for each switch.
CODED = {"z_min_m": 1.0, "frame_rate_hz": 50, "exposure_us": 8000, "apertures": ["circular", "pair-A"]}


class CodedSweep(DaemonTestCase):
    """A sweep whose frames alternate between aperture patterns, each switched between exposures."""


    def check_alternating(self, strategy):
        final, meta, _ = capture(self.d, "sweep", dict(CODED, sync=strategy))
        self.assertEqual(final["state"], "done", final)
        n = meta["plan"]["frame_count"]
        self.assertGreaterEqual(n, 4)
        planned = ["circular" if k % 2 == 0 else "pair-A" for k in range(n)]
        self.assertEqual([s.get("planned_pattern") for s in meta["slots"]], planned)
        self.assertEqual(set(meta["apertures"]), {"circular", "pair-A"})
        # One switch per slot after the first, each ready before its slot's planned exposure.
        commits = meta["aperture_schedule"]["commits"]
        self.assertEqual([c["slot"] for c in commits], list(range(n)))
        self.assertNotIn("error", meta["aperture_schedule"])
        # The session is complete exactly when every frame saw its own pattern (and was on plan).
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])
        for s in meta["slots"]:
            if "pattern" in s and s["pattern"] not in (None, s["planned_pattern"]):
                self.assertFalse(s["ok"], s)
                self.assertTrue(any(r.startswith("wrong pattern") for r in s["reasons"]), s)
        return meta

    def test_controller_master_shows_each_slots_pattern_for_its_whole_exposure(self):
        meta = self.check_alternating("controller_master")
        self.assertEqual(meta["status"], "complete", meta["status_reason"])
        frames = meta["frames"]
        self.assertEqual([f["aperture_pattern"] for f in frames],
                         [meta["slots"][f["slot"]]["planned_pattern"] for f in frames])
        # The simulated camera renders each frame through the pattern the LCoS showed: pair-A
        # passes less light than the open disc, so every pair-A frame is darker than its neighbours.
        means = page_means(f"{self.d.data}/sessions/{meta['session']}/frames.tif")
        for k, f in enumerate(frames):
            if f["aperture_pattern"] == "pair-A":
                for j in (k - 1, k + 1):
                    if 0 <= j < len(frames):
                        self.assertLess(means[k], means[j] * 0.95, (k, j, means))

    def test_camera_master(self):
        self.check_alternating("camera_master")

    def test_host_trigger(self):
        self.check_alternating("host_trigger")

    def test_free_run(self):
        self.check_alternating("free_run")

    def test_one_pattern_is_shown_for_the_whole_sweep(self):
        final, meta, _ = capture(self.d, "sweep", dict(SWEEP, apertures=["pair-A"]))
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(len(meta["aperture_schedule"]["commits"]), 1)
        self.assertTrue(all(f["aperture_pattern"] == "pair-A" for f in meta["frames"]), meta["frames"][:2])

    def test_an_exposure_that_leaves_no_time_to_switch_is_refused_naming_the_field(self):
        with self.d.client() as c:
            for method in ("capture.plan", "capture.start"):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call(method, {"mode": "sweep", "process": False, "params": dict(CODED, exposure_us=18000)})
                self.assertEqual(e.exception.data["field"], "params.params.apertures", method)
                self.assertIn("exposure_us at most", str(e.exception), method)
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.start", {"mode": "sweep", "params": dict(CODED, apertures=[])})
            self.assertEqual(e.exception.data["field"], "params.params.apertures")
            self.assertEqual(c.call("system.status")["state"], "idle")

    def test_the_default_exposure_leaves_the_switch_its_time(self):
        params = {k: v for k, v in CODED.items() if k != "exposure_us"}
        with self.d.client() as c:
            plan = c.call("capture.plan", {"mode": "sweep", "params": params})
        # 50 fps: 20 ms less the mock LCoS's 5 ms switch and 1 ms, not 90 % of the period.
        self.assertAlmostEqual(plan["derived"]["exposure_us"], 14000.0, delta=1.0)
        self.assertEqual([f["aperture_pattern"] for f in plan["frames"][:3]], ["circular", "pair-A", "circular"])
        final, meta, _ = capture(self.d, "sweep", params)
        self.assertEqual(final["state"], "done", final)
        self.assertEqual(meta["status"] == "complete", all(s["ok"] for s in meta["slots"]), meta["status_reason"])

if __name__ == "__main__":
    unittest.main()
