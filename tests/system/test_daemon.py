"""psfcamd over its socket: the Python client, the psfcam CLI and socat (an independent client)."""

import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import unittest

import psfcam
from daemon_fixture import Daemon, DaemonTestCase, run_cli, small_rig, tiffinfo_messages, tifffile_warnings, wait_for_frames, wait_until


def raw_exchange(sock_path, payload: bytes, timeout=10.0, lines=1):
    """Sends raw bytes and returns the first `lines` reply lines (bypasses every client library)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    s.connect(sock_path)
    s.sendall(payload)
    buf = b""
    deadline = time.monotonic() + timeout
    while buf.count(b"\n") < lines and time.monotonic() < deadline:
        chunk = s.recv(65536)
        if not chunk:
            break
        buf += chunk
    s.close()
    return [json.loads(l) for l in buf.split(b"\n")[:lines] if l]


class DaemonBasics(DaemonTestCase):
    def test_hello_lists_methods_and_modes(self):
        with self.d.client() as c:
            h = c.call("system.hello", {"client": "test"})
        self.assertEqual(h["protocol"], "1.0")
        self.assertIn("capture.start", h["capabilities"]["methods"])
        self.assertIn("sweep", h["capabilities"]["modes"])
        self.assertIn("mock", h["capabilities"]["backends"])

    def test_status_reports_state_devices_counters(self):
        with self.d.client() as c:
            st = c.call("system.status")
        self.assertIn(st["state"], ("idle",))
        self.assertIn("camera", st["devices"])
        self.assertTrue(st["devices"]["camera"]["connected"])
        for k in ("expected", "acquired", "dropped", "saved"):
            self.assertIn(k, st["counters"])
        self.assertGreaterEqual(st["uptime_s"], 0)

    def test_device_describe_get_set(self):
        with self.d.client() as c:
            names = [d["name"] for d in c.call("device.list")]
            self.assertIn("focus", names)
            desc = c.call("device.describe", {"name": "camera"})
            self.assertEqual(desc["backend"], "mock")
            self.assertIn("max_frame_rate_hz", desc["limits"])
            after = c.call("device.set", {"name": "camera", "settings": {"gain_db": 6}})
            self.assertEqual(after["gain_db"], 6)
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("device.set", {"name": "camera", "settings": {"gain_db": 99}})
            self.assertEqual(e.exception.name, "invalid_params")
            self.assertEqual(e.exception.data["field"], "params.settings.gain_db")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("device.describe", {"name": "toaster"})
            self.assertEqual(e.exception.name, "not_found")
            c.call("device.set", {"name": "camera", "settings": {"gain_db": 0}})

    def test_plan_reports_schedule_and_limits(self):
        with self.d.client() as c:
            plan = c.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": 0.4}})
            self.assertTrue(plan["feasible"], plan["violations"])
            self.assertGreaterEqual(plan["frame_count"], 15)
            self.assertEqual(len(plan["frames"]), plan["frame_count"])
            # 5 cm to infinity: about 160 frames, within the 400-frame limit, but beyond the travel.
            bad = c.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": 0.05, "frame_rate_hz": 120}})
            self.assertFalse(bad["feasible"])
            self.assertIn("travel", {v["limit"] for v in bad["violations"]})
            # 12 mm: about 2200 frames, refused before they are laid out.
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": 0.012, "frame_rate_hz": 120}})
            self.assertEqual(e.exception.data["limit"], "max_frames_per_stack")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.plan", {"mode": "sweep", "params": {"frame_rate_hz": "fast"}})
            self.assertEqual(e.exception.data["field"], "params.params.frame_rate_hz")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.plan", {"mode": "sweep", "params": {"warp": 9}})
            self.assertEqual(e.exception.data["field"], "params.params.warp")

    def test_bad_input_gets_the_right_error_and_the_daemon_keeps_serving(self):
        sock = self.d.sock
        self.assertEqual(raw_exchange(sock, b"{oops\n")[0]["error"]["code"], -32700)
        self.assertEqual(raw_exchange(sock, b"[]\n")[0]["error"]["code"], -32600)
        r = raw_exchange(sock, b'{"jsonrpc":"2.0","id":5,"method":"no.such"}\n')[0]
        self.assertEqual((r["id"], r["error"]["code"]), (5, -32601))
        r = raw_exchange(sock, b'{"jsonrpc":"2.0","id":6,"method":"session.list","params":{"limit":"x"}}\n')[0]
        self.assertEqual(r["error"]["code"], -32602)
        self.assertEqual(r["error"]["data"]["field"], "params.limit")
        r = raw_exchange(sock, b'{"jsonrpc":"2.0","id":7,"method":"session.list","params":{"limit":0}}\n')[0]
        self.assertEqual(r["error"]["data"]["field"], "params.limit")
        # A 10 MiB line: refused with the limit named, and the same connection still answers.
        big = b'{"jsonrpc":"2.0","id":8,"method":"system.status","params":{"x":"' + b"a" * (10 << 20) + b'"}}\n'
        replies = raw_exchange(sock, big + b'{"jsonrpc":"2.0","id":9,"method":"system.status"}\n', timeout=30, lines=2)
        self.assertEqual(replies[0]["error"]["code"], -32600)
        self.assertEqual(replies[0]["error"]["data"]["limit"], "max_message_bytes")
        self.assertEqual(replies[1]["id"], 9)
        self.assertIn("state", replies[1]["result"])
        with self.d.client() as c:
            self.assertIn("state", c.call("system.status"))

    def test_aperture_optimize_runs_the_chosen_search(self):
        # A small budget (400 patterns x 2 generations) keeps it short; what is checked is that the
        # daemon runs the search asked for and reports it, and refuses what it cannot do by name.
        with self.d.client() as c:
            job = c.call("aperture.optimize", {"sigma": 0.01, "population": 400, "generations": 2,
                                               "search": "random_linear", "patience": 20})["job"]
            final = c.wait_job(job, timeout=120)
            self.assertEqual(final["state"], "done", final)
            res = final["result"]
            self.assertEqual(res["search"]["method"], "randomised linear (fig 3.2)", res["search"])
            self.assertEqual(res["search"]["patience"], 20)
            self.assertGreater(res["evaluations"], 0)
            self.assertGreater(res["R"], 0.0)
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("aperture.optimize", {"sigma": 0.01, "search": "annealing"})
            self.assertEqual(e.exception.data["field"], "params.search")
            # The GA keeps `keep` of `population`: a smaller population is refused when the job
            # starts, naming the field.
            job = c.call("aperture.optimize", {"sigma": 0.01, "population": 30, "keep": 40})["job"]
            final = c.wait_job(job, timeout=60)
            self.assertEqual((final["state"], final["error"]["data"]["field"]), ("failed", "params.keep"), final)
            job = c.call("aperture.optimize", {"sigma": 0.01, "pair": True, "search": "random"})["job"]
            final = c.wait_job(job, timeout=60)
            self.assertEqual(final["state"], "failed", final)
            self.assertEqual(final["error"]["data"]["field"], "params.search", final["error"])

    def test_session_read_refuses_paths_outside_the_session(self):
        with self.d.client() as c:
            final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
            self.assertEqual(final["state"], "done", final)
            s = final["session"]
            for bad in ("../../psfcamd.json", "/etc/passwd", "../other-session/meta.json", "..", "."):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("session.read", {"session": s, "file": bad})
                self.assertEqual(e.exception.name, "invalid_params", bad)
                self.assertEqual(e.exception.data["field"], "params.file")
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("session.read", {"session": "../data", "file": "x"})
            self.assertEqual(e.exception.data["field"], "params.session")
            r = c.call("session.read", {"session": s, "file": "meta.json"})
            self.assertTrue(r["eof"])
            meta = json.loads(__import__("base64").b64decode(r["data"]))
            self.assertEqual(meta["status"], "complete", meta.get("status_reason"))
            self.assertEqual([f["aperture_pattern"] for f in meta["frames"]], ["A", "B"])

    def test_sweep_capture_with_events_and_session_files(self):
        with self.d.client() as c:
            c.subscribe()
            started = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}, "process": False})
            seen = set()
            final = c.wait_job(started["job"], on_event=lambda ev: seen.add(ev["method"]), timeout=120)
            self.assertEqual(final["state"], "done", final)
            self.assertIn("event.frame", seen)
            self.assertIn("event.progress", seen)
            self.assertIn("event.state", seen)
            desc = c.call("session.describe", {"session": final["session"]})
            meta = desc["meta"]
            self.assertEqual(meta["status"], "complete", meta.get("status_reason"))
            # The rig's latency probe: the mock loops the exposure line back to the strobe input
            # after 35 us with 3 us Gaussian jitter, so the mean of 8 pulses is 35 +- 4 (4 sigma).
            lat = meta["trigger_latency"]
            self.assertTrue(lat["measured"], lat)
            # Every pulse is fired; an edge whose waiter is descheduled past its 5 ms window on a
            # loaded machine is reported missed (and warned about), so at least half must be seen.
            self.assertEqual(lat["pulses"], 8)
            self.assertGreaterEqual(lat["observed"], 4, lat)
            self.assertAlmostEqual(lat["mean_us"], 35.0, delta=4.5)
            self.assertLess(lat["std_us"], 10.0)
            self.assertEqual(c.call("system.status")["trigger_latency"]["mean_us"], lat["mean_us"])
            plan_frames = meta["plan"]["frame_count"]
            self.assertEqual(len(meta["frames"]), plan_frames - meta["counters"]["missing"])
            # Every scheduled slot is either saved or counted missing. On a loaded machine the
            # simulated camera can fall behind and lose a few; more than half must arrive.
            self.assertGreater(len(meta["frames"]), plan_frames // 2)
            names = {f["name"] for f in desc["files"]}
            self.assertLessEqual({"frames.tif", "meta.json"}, names)
            f0 = meta["frames"][0]
            for k in ("sequence", "sensor_timestamp_ns", "host_monotonic_ns", "host_realtime_ns", "commanded_position_mm",
                      "measured_position_mm", "focus_distance_m", "exposure_us", "gain_db", "aperture_pattern"):
                self.assertIn(k, f0)
            # Frames go from near focus to far: measured positions move monotonically.
            pos = [f["measured_position_mm"] for f in meta["frames"]]
            self.assertTrue(all(b > a for a, b in zip(pos, pos[1:])) or all(b < a for a, b in zip(pos, pos[1:])), pos)
            # The commanded and measured positions agree within half a frame step.
            step = abs(meta["plan"]["derived"]["actuator_speed_mm_s"]) / meta["plan"]["derived"]["frame_rate_hz"]
            for f in meta["frames"]:
                self.assertLess(abs(f["measured_position_mm"] - f["commanded_position_mm"]), 0.6 * step)
            # The rig's controller pulses the exposures at the planned positions, so the frames sit
            # on the schedule; the bound leaves room for the readback being polled late on a
            # loaded machine.
            res = final["result"]
            self.assertEqual(res["sync"], "controller_master", res)
            self.assertEqual(meta["sync"]["strategy"], "controller_master")
            self.assertLess(abs(res["schedule_phase_steps"]), 0.25, res)

    def test_busy_and_abort(self):
        with self.d.client() as c:
            c.subscribe(["done", "state"])
            # A slow sweep (30 fps) so the second start meets a running capture.
            job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4, "frame_rate_hz": 30},
                                           "process": False})["job"]
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}})
            self.assertEqual(e.exception.name, "busy")
            ab = c.call("capture.abort")
            self.assertTrue(ab["aborted"])
            final = c.wait_job(job, timeout=60)
            self.assertEqual(final["state"], "cancelled", final)
            st = self.d.wait_state(c, ["idle"])
            self.assertEqual(st["state"], "idle")
            if final["session"]:
                meta = c.call("session.describe", {"session": final["session"]})["meta"]
                self.assertIn(meta["status"], ("incomplete", "failed"))

    def test_cli_status_plan_sessions_get_and_exit_codes(self):
        sock = self.d.sock
        r = run_cli(sock, "--json", "status", check=True)
        self.assertIn("state", json.loads(r.stdout))
        r = run_cli(sock, "plan", "sweep", "--set", "z_min_m=0.4", check=True)
        self.assertIn("feasible", r.stdout)
        r = run_cli(sock, "-q", "capture", "coded_pair", "--set", "exposure_us=3000", "--no-process", "--wait")
        self.assertEqual(r.returncode, 0, r.stderr)
        sessions = json.loads(run_cli(sock, "--json", "sessions", check=True).stdout)
        # Newest first, even when other tests' sweeps were made in the same second.
        self.assertEqual(sessions[0]["mode"], "coded_pair", sessions[:3])
        s = sessions[0]["session"]
        dest = os.path.join(self.d.dir, "got-frames.tif")
        run_cli(sock, "-q", "get", s, "frames.tif", dest, check=True)
        self.assertEqual(os.path.getsize(dest), os.path.getsize(os.path.join(self.d.data, "sessions", s, "frames.tif")))
        # Exit codes: usage 2, daemon error 3, connection 4.
        self.assertEqual(run_cli(sock, "capture").returncode, 2)
        self.assertEqual(run_cli(sock, "devices", "toaster").returncode, 3)
        self.assertEqual(run_cli(os.path.join(self.d.dir, "nope.sock"), "status").returncode, 4)
        r = run_cli(sock, "raw", '{"jsonrpc":"2.0","id":1,"method":"device.list"}')
        self.assertEqual(r.returncode, 0)
        self.assertIn("camera", r.stdout)

    def test_sweep_frames_stream_into_the_pipeline_during_the_capture(self):
        with self.d.client() as c:
            c.subscribe(["done"])
            job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}})["job"]
            final = c.wait_job(job, timeout=180)
            self.assertEqual(final["state"], "done", final)
            res = final["result"]
            report = res["pipeline"]
            self.assertNotIn("error", report)
            if res["missing"] == 0:
                # Every slot filled: the run used the frames pushed while they arrived and the
                # in-focus image accumulated then, and did not read frames.tif back.
                self.assertEqual(res["streamed_to_pipeline"], res["frames_expected"])
                self.assertEqual(report["input"]["source"], "frames streamed during the capture")
                aif = [st for st in report["stages"] if st["name"] == "all_in_focus"][0]
                stab = [st for st in report["stages"] if st["name"] == "stabilise"]
                warped = bool(stab) and stab[0]["model"].get("motion_model", "identity") != "identity"
                if warped:
                    # The stabiliser chose to warp the frames (its own model choice on this
                    # stack's noise): the live sums are of unwarped frames and must not be used.
                    self.assertEqual(aif["model"].get("streamed_not_used"), "stabilisation warped the frames")
                else:
                    self.assertIn("accumulated while the frames arrived", aif["model"].get("source", ""), aif["model"])
            else:
                # A slot stayed empty (a loaded machine): the run must fall back to frames.tif.
                self.assertTrue(report["input"]["source"].endswith(final["session"]), report["input"])
            described = c.call("session.describe", {"session": final["session"]})
            names = {f["name"] for f in described["files"]}
            self.assertLessEqual({"allfocus.tif", "index.tif", "depth.tif", "report.json", "allfocus.png"}, names)
            # The actuator's park and the session's finish (the stack synced, meta.json written) ran
            # beside the pipeline; both are over once the job is done, and the run read the meta the
            # finish wrote.
            meta = described["meta"]
            self.assertEqual(meta["status"], res["status"])
            self.assertEqual(len(meta["frames"]), res["frames_saved"])
            self.assertIn("sync", meta)
            self.assertIn("frames.tif", names)
            self.assertFalse(os.path.exists(os.path.join(res["path"], "frames.tif.partial")))
            self.assertEqual(report["input"]["meta"], os.path.join(res["path"], "meta.json"))
            focus = c.call("device.get", {"name": "focus"})
            park = c.call("device.describe", {"name": "focus"})["limits"]["park_mm"]
            self.assertAlmostEqual(focus["position_mm"], park, places=6)
            self.assertAlmostEqual(focus["target_mm"], park, places=6)
            self.assertEqual(c.call("system.status")["state"], "idle")
            # A re-run reads the stored frames.
            rerun = c.call("pipeline.run", {"session": final["session"]})["job"]
            again = c.wait_job(rerun, timeout=180)
            self.assertEqual(again["state"], "done", again)
            self.assertTrue(again["result"]["input"]["source"].endswith(final["session"]))

    @unittest.skipUnless(shutil.which("socat"), "socat not installed")
    def test_socat_as_an_independent_client(self):
        req = b'{"jsonrpc":"2.0","id":42,"method":"system.status"}\n'
        out = subprocess.run(["socat", "-t", "5", "-", "UNIX-CONNECT:" + self.d.sock], input=req, capture_output=True,
                             timeout=20).stdout
        reply = json.loads(out.splitlines()[0])
        self.assertEqual(reply["id"], 42)
        self.assertIn("state", reply["result"])


class DaemonLimits(unittest.TestCase):
    def test_max_clients_is_enforced_with_a_named_error(self):
        d = Daemon(overrides={"limits": {"max_clients": 2}}).start()
        try:
            a = d.client()
            # The fixture's readiness probe may still be counted until the daemon reads its EOF.
            wait_until(lambda: a.call("system.status")["clients"] == 1, 10, "probe connection released")
            b = d.client()
            b.call("system.status")
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(5)
            s.connect(d.sock)
            reply = json.loads(s.makefile().readline())
            self.assertEqual(reply["error"]["data"]["limit"], "max_clients")
            s.close()
            a.close()
            wait_until(lambda: b.call("system.status")["clients"] == 1, 10, "closed client released")
            with d.client() as c:
                self.assertIn("state", c.call("system.status"))
            b.close()
        finally:
            d.cleanup()

    def test_frames_per_stack_and_disk_limits(self):
        d = Daemon(overrides={"limits": {"max_frames_per_stack": 5, "min_free_disk_mb": 1e12}}).start()
        try:
            with d.client() as c:
                # Past max_frames_per_stack the plan is refused before any frame is laid out; the
                # refusal still names every limit the frame count breaks.
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": 0.4}})
                self.assertEqual((e.exception.name, e.exception.data["limit"]), ("limit_exceeded", "max_frames_per_stack"))
                limits = {v["limit"] for v in e.exception.data["violations"]}
                self.assertLessEqual({"max_frames_per_stack", "min_free_disk_mb"}, limits)
                plan = c.call("capture.plan", {"mode": "coded_pair"})
                self.assertIn("min_free_disk_mb", {v["limit"] for v in plan["violations"]})
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}})
                self.assertEqual(e.exception.name, "limit_exceeded")
                self.assertIn(e.exception.data["limit"], ("max_frames_per_stack", "min_free_disk_mb"))
                self.assertEqual(c.call("system.status")["state"], "idle")
        finally:
            d.cleanup()


class CrashRecovery(unittest.TestCase):
    def test_kill9_mid_capture_leaves_earlier_sessions_intact_and_the_cut_one_incomplete(self):
        d = Daemon().start()
        try:
            with d.client() as c:
                done = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
                self.assertEqual(done["state"], "done")
                first = done["session"]
                c.subscribe(["frame"])
                started = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4, "frame_rate_hz": 20},
                                                   "process": False})
                # Wait for a few frames to reach the disk, then kill -9.
                wait_for_frames(c, 3, 30)
            d.kill9()
            cut = started["session"]
            d.start()
            with d.client() as c:
                m1 = c.call("session.describe", {"session": first})["meta"]
                self.assertEqual(m1["status"], "complete")
                m2 = c.call("session.describe", {"session": cut})["meta"]
                self.assertEqual(m2["status"], "incomplete", m2.get("status_reason"))
                self.assertGreaterEqual(len(m2["frames"]), 3)
                files = {f["name"] for f in c.call("session.describe", {"session": cut})["files"]}
                self.assertIn("frames.tif", files)
                self.assertNotIn("frames.tif.partial", files)
                self.assertEqual(c.call("system.status")["state"], "idle")
        finally:
            d.cleanup()

    def test_sigterm_stops_cleanly(self):
        d = Daemon().start()
        try:
            self.assertEqual(d.stop(), 0)
            self.assertFalse(os.path.exists(d.sock))
        finally:
            d.cleanup()


class DeviceLoss(unittest.TestCase):
    def test_camera_lost_mid_capture_faults_names_the_device_and_recovers(self):
        d = Daemon().start()
        try:
            with d.client() as c:
                c.subscribe(["frame", "done", "state"])
                job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4, "frame_rate_hz": 20},
                                               "process": False})["job"]
                wait_for_frames(c, 1, 30)
                c.call("device.set", {"name": "camera", "settings": {"inject_fault": "disconnect"}})
                final = c.wait_job(job, timeout=60)
                self.assertEqual(final["state"], "failed")
                self.assertEqual(final["error"]["data"]["device"], "camera")
                self.assertEqual(final["error"]["data"]["kind"], "lost")
                st = c.call("system.status")
                self.assertIn(st["state"], ("fault", "idle"))
                # The daemon reconnects by itself and returns to idle without a restart.
                st = d.wait_state(c, ["idle"], timeout=20)
                self.assertTrue(st["devices"]["camera"]["connected"])
                meta = c.call("session.describe", {"session": final["session"]})["meta"]
                self.assertIn(meta["status"], ("incomplete", "failed"))
                # The actuator was stopped and parked, not left mid-sweep.
                focus = c.call("device.get", {"name": "focus"})
                park = c.call("device.describe", {"name": "focus"})["limits"]["park_mm"]
                self.assertAlmostEqual(focus["position_mm"], park, delta=1e-6)
                self.assertAlmostEqual(focus["target_mm"], park, delta=1e-6)
        finally:
            d.cleanup()


class ManualDiffuser(unittest.TestCase):
    """diffusion_pair on a rig whose diffuser is placed by hand: the job waits for capture.continue."""

    def test_job_waits_for_the_user_and_continues(self):
        rig = small_rig("sim-voicecoil")
        rig["devices"]["diffuser"] = {"backend": "mock", "motorised": False}
        d = Daemon(rig=rig).start()
        try:
            with d.client() as c:
                c.subscribe(["state", "warning", "done"])
                # Nothing waits yet: continue is refused with the state named.
                with self.assertRaises(psfcam.RpcError) as err:
                    c.call("capture.continue")
                self.assertEqual(err.exception.data["state"], "idle")
                job = c.call("capture.start", {"mode": "diffusion_pair", "process": False})["job"]
                st = d.wait_state(c, ["waiting_for_user"], timeout=30)
                self.assertIn("diffuser", st["state_reason"])
                # It keeps waiting: no time-out moves it on by itself.
                time.sleep(0.5)
                self.assertEqual(c.call("system.status")["state"], "waiting_for_user")
                self.assertEqual(c.call("job.status", {"job": job})["state"], "running")
                self.assertEqual(c.call("capture.continue")["job"], job)
                # The clear frame was taken before the wait; the diffused one follows the continue.
                c.wait_job(job, timeout=60)
                final = c.call("job.status", {"job": job})
                self.assertEqual(final["state"], "done", final)
                meta = c.call("session.describe", {"session": final["session"]})["meta"]
                self.assertEqual([f["diffuser_in"] for f in meta["frames"]], [False, True])
                self.assertFalse(meta["plan"]["derived"]["motorised_diffuser"])
        finally:
            d.cleanup()


def _can_mount_tmpfs():
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    probe = tempfile.mkdtemp(prefix="psfcam-mnt-")
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", probe], capture_output=True).returncode == 0
        if ok:
            subprocess.run(["umount", probe], capture_output=True)
        return ok
    finally:
        os.rmdir(probe)


@unittest.skipUnless(_can_mount_tmpfs(), "needs root and tmpfs mounts (a real full disk)")
class FullDisk(unittest.TestCase):
    """The data dir is an 8 MiB tmpfs; once the sweep has started, another writer fills it."""

    def test_full_disk_mid_capture_gives_an_io_error_and_loses_no_complete_frame(self):
        d = Daemon(overrides={"limits": {"min_free_disk_mb": 0}})
        os.makedirs(d.data)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", d.data], check=True)
        ballast = os.path.join(d.data, "ballast")
        try:
            d.start()
            with d.client() as c:
                c.subscribe(["frame", "warning", "done"])
                job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4, "frame_rate_hz": 20},
                                               "process": False})["job"]
                wait_for_frames(c, 1, 60)
                # Leave less than one 160 KiB frame free (the daemon writes meanwhile, so the
                # ballast may itself meet the full disk: that is the point).
                with open(ballast, "wb") as f:
                    try:
                        while True:
                            st = os.statvfs(d.data)
                            free = st.f_bavail * st.f_frsize
                            if free <= 100 * 1024:
                                break
                            f.write(b"\0" * min(64 * 1024, free - 100 * 1024))
                            f.flush()
                    except OSError:
                        pass
                final = c.wait_job(job, timeout=120)
                self.assertEqual(final["state"], "failed", final)
                self.assertEqual(final["error"]["code"], -32006, final["error"])  # io_error
                self.assertIn("disk full", final["error"]["message"])
                self.assertIn("path", final["error"]["data"])
                # The daemon carries on serving and is ready for the next capture.
                self.assertEqual(d.wait_state(c, ["idle"], timeout=10)["state"], "idle")
                cut = final["session"]
                # The operator frees the disk: the next capture recovers the cut session with every
                # frame that reached the disk whole.
                os.remove(ballast)
                warnings = []
                job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}, "process": False})["job"]
                done = c.wait_job(job, timeout=120, on_event=lambda ev: warnings.append(ev["params"]))
                self.assertEqual(done["state"], "done", done)
                meta = c.call("session.describe", {"session": cut})["meta"]
                self.assertEqual(meta["status"], "incomplete", meta["status_reason"])
                saved = len(meta["frames"])
                self.assertGreaterEqual(saved, 1)
                path = os.path.join(d.data, "sessions", cut, "frames.tif")
                self.assertFalse(os.path.exists(path + ".partial"))
                # Every recovered record has its whole 320x256 16-bit page in frames.tif.
                dest = os.path.join(d.dir, "cut.tif")
                run_cli(d.sock, "-q", "get", cut, "frames.tif", dest, check=True)
                self.assertEqual(os.path.getsize(dest), os.path.getsize(path))
                self.assertGreaterEqual(os.path.getsize(path), saved * 320 * 256 * 2)
                # Sealed after its last whole page: both readers see exactly those, without warnings.
                self.assertEqual(tifffile_warnings(path), (saved, []))
                self.assertEqual(tiffinfo_messages(path), (saved, ""))
                # Either the failed finish left it for recovery (and the warning says so), or the
                # final meta.json still fitted and it was finished as incomplete at once.
                codes = [w.get("code") for w in warnings]
                self.assertTrue("session_recovered" in codes or "disk full" in meta["status_reason"],
                                (codes, meta["status_reason"]))
        finally:
            d.stop()
            subprocess.run(["umount", d.data], capture_output=True)
            d.cleanup()

    def test_disk_full_as_a_processed_sweep_ends_fails_with_a_named_path_and_keeps_every_frame(self):
        """The frames fit and little more: the session's finish and the pipeline's results, which run
        side by side once the last frame is in, meet the full disk. Which of them fails first is a
        race; either way the job fails naming what it could not write, the daemon carries on, and
        every frame stays."""
        d = Daemon(overrides={"limits": {"min_free_disk_mb": 0}})
        os.makedirs(d.data)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", d.data], check=True)
        ballast = os.path.join(d.data, "ballast")
        params = {"z_min_m": 0.4}
        try:
            d.start()
            with d.client() as c:
                # A first, unprocessed capture measures what the sweep's session takes on disk.
                first = c.wait_job(c.call("capture.start", {"mode": "sweep", "params": params,
                                                            "process": False})["job"], timeout=120)
                self.assertEqual(first["state"], "done", first)
                frames = first["result"]["frames_saved"]
                c.call("session.delete", {"session": first["session"]})
                # What the plan asks to be free (5 % over the 320x256 16-bit frames, and 1 MiB) and a
                # little more: room for the frames and their records, not for the results (four float
                # images of 320 KiB and their previews).
                st = os.statvfs(d.data)
                leave = int(frames * 320 * 256 * 2 * 1.05) + (1 << 20) + 64 * 1024
                with open(ballast, "wb") as f:
                    f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
                job = c.call("capture.start", {"mode": "sweep", "params": params})["job"]
                final = c.wait_job(job, timeout=180)
                self.assertEqual(final["state"], "failed", final)
                # io_error (the session could not be finished) or pipeline_error (a result could not
                # be written), naming the file.
                self.assertIn(final["error"]["code"], (-32006, -32007), final["error"])
                named = final["error"]["data"].get("path", final["error"]["data"].get("field", ""))
                self.assertTrue(named.startswith(d.data), final["error"])
                self.assertEqual(d.wait_state(c, ["idle"], timeout=10)["state"], "idle")
                cut = final["session"]
                # Freed, the next capture runs (and recovers the cut session if its finish failed).
                os.remove(ballast)
                done = c.wait_job(c.call("capture.start", {"mode": "sweep", "params": params,
                                                           "process": False})["job"], timeout=120)
                self.assertEqual(done["state"], "done", done)
                meta = c.call("session.describe", {"session": cut})["meta"]
                self.assertEqual(len(meta["frames"]), frames, meta.get("status_reason"))
                self.assertEqual(tifffile_warnings(os.path.join(d.data, "sessions", cut, "frames.tif")),
                                 (frames, []))
        finally:
            d.stop()
            subprocess.run(["umount", d.data], capture_output=True)
            d.cleanup()

if __name__ == "__main__":
    unittest.main()
