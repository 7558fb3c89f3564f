"""psfcamd against hostile or careless requests about sizes and files: every method's cost is
checked before the work, client-named files stay inside the allowed folders, the daemon's own
files are private to its group, and session records stay truthful after faults."""

import json
import os
import random
import socket
import stat
import struct
import subprocess
import threading
import time
import unittest
import zlib

import tempfile

import psfcam
from batch_fixture import SIM_SETS
from daemon_fixture import PSFCAM, Daemon, DaemonTestCase, small_rig, tiffinfo_messages, tifffile_warnings


def rss_kib(pid, field="VmRSS"):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise AssertionError(f"no {field} for pid {pid}")


def raw_call(sock_path, method, params, timeout=30.0):
    """One request over a raw socket; returns (reply bytes, decoded reply)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    s.connect(sock_path)
    s.sendall((json.dumps({"jsonrpc": "2.0", "id": 1, "method": method, "params": params}) + "\n").encode())
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(1 << 20)
        if not chunk:
            break
        buf += chunk
    s.close()
    return buf, json.loads(buf)


def png_declaring(width, height):
    """A small PNG whose header declares width x height 8-bit grey pixels (a few rows of data)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xffffffff)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\0" * (width + 1) * 4)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def tiff_declaring(width, height):
    """A TIFF header and directory declaring width x height float32 grey pixels, with no pixel data."""
    entries = [(256, 4, width), (257, 4, height), (258, 3, 32), (259, 3, 1), (262, 3, 1), (273, 4, 4096),
               (277, 3, 1), (278, 4, height), (279, 4, width * height * 4), (339, 3, 3)]
    ifd = struct.pack("<H", len(entries))
    for tag, kind, value in entries:
        ifd += struct.pack("<HHI", tag, kind, 1) + (struct.pack("<HH", value, 0) if kind == 3 else struct.pack("<I", value))
    return b"II*\0" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0)


class CostBeforeWork(DaemonTestCase):
    def test_a_tiny_circle_of_confusion_is_refused_before_any_frame_is_built(self):
        before = rss_kib(self.d.proc.pid, "VmHWM")
        for coc in (1e-4, 1e-5, 1e-300):
            for method in ("capture.plan", "capture.start"):
                raw, reply = raw_call(self.d.sock, method, {"mode": "sweep", "params": {"coc_px": coc}})
                self.assertIn("error", reply, (method, coc))
                err = reply["error"]
                self.assertEqual(err["data"]["name"], "limit_exceeded", err)
                self.assertEqual(err["data"]["limit"], "max_frames_per_stack", err)
                self.assertGreater(err["data"]["frame_count"], 400)
                self.assertLess(len(raw), 16384, "the refusal carries no schedule")
        # 336 301 frames were once built for 1e-4 (+483 MB): nothing of that size now.
        self.assertLess(rss_kib(self.d.proc.pid, "VmHWM") - before, 32 * 1024)
        with self.d.client() as c:
            self.assertEqual(c.call("system.status")["state"], "idle")

    def test_every_limit_the_count_breaks_is_named_in_the_refusal(self):
        with self.d.client() as c:
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("capture.plan", {"mode": "sweep", "params": {"coc_px": 1e-3, "frame_rate_hz": 20}})
            limits = {v["limit"] for v in e.exception.data["violations"]}
            self.assertIn("max_frames_per_stack", limits)

    def test_aperture_optimize_refuses_a_search_past_its_evaluation_budget(self):
        with self.d.client() as c:
            for params, limit in (({"population": 100000, "generations": 10000}, "max_single_evaluations"),
                                  ({"pair": True, "population": 20000, "generations": 100}, "max_pair_evaluations")):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("aperture.optimize", {"sigma": 0.01, **params})
                self.assertEqual((e.exception.name, e.exception.data["limit"]), ("limit_exceeded", limit))
            self.assertEqual([j for j in c.call("job.list") if j["state"] in ("queued", "running")], [])

    def test_random_valid_params_stay_within_their_budgets(self):
        # Each method's reply is bounded by what its limits allow (the plan: at most
        # max_frames_per_stack = 400 frame records of < 512 bytes), no reply is an internal error,
        # and the daemon's peak RSS grows by less than 64 MiB over the run.
        rng = random.Random(17)
        before = rss_kib(self.d.proc.pid, "VmHWM")
        budget = 400 * 512 + 65536

        def logu(lo, hi):
            return 10 ** rng.uniform(lo, hi)

        def sweep():
            p = {"coc_px": logu(-300, 2), "z_min_m": logu(-3, 6)}
            if rng.random() < 0.5:
                p["z_max_m"] = p["z_min_m"] * (1 + logu(-6, 3))
            if rng.random() < 0.5:
                p["frame_rate_hz"] = logu(-3, 4)
            if rng.random() < 0.3:
                p["exposure_us"] = logu(-3, 7)
            return {"mode": "sweep", "params": p}

        def pair():
            mode = rng.choice(["coded_pair", "coded_single", "diffusion_pair"])
            return {"mode": mode, "params": {"exposure_us": logu(-3, 7), "gain_db": rng.uniform(0, 60)}}

        def evaluate():
            pats = [rng.choice(["circular", "levin", "veeraraghavan", "sigma-0.005", "pair-A", "gaussian:0.3"])
                    for _ in range(rng.randint(1, 16))]
            p = {"patterns": pats, "sigma": logu(-6, 0)}
            if rng.random() < 0.5:
                p["blur_px"] = rng.uniform(0.01, 256)
            return p

        calls = 0
        for i in range(240):
            kind = rng.random()
            if kind < 0.6:
                method, params = "capture.plan", sweep()
            elif kind < 0.8:
                method, params = "capture.plan", pair()
            elif kind < 0.9:
                method, params = "aperture.evaluate", evaluate()
            else:
                method, params = "session.list", {"limit": rng.randint(1, 10000)}
            raw, reply = raw_call(self.d.sock, method, params)
            calls += 1
            self.assertLess(len(raw), budget, (method, params))
            if "error" in reply:
                self.assertNotEqual(reply["error"]["code"], -32603, (method, params, reply["error"]))
        self.assertEqual(calls, 240)
        self.assertLess(rss_kib(self.d.proc.pid, "VmHWM") - before, 64 * 1024)


class JobBudget(unittest.TestCase):
    """pipeline.run, pipeline.refocus and aperture.evaluate are refused past limits.max_job_bytes
    from the session's headers and the params, before any pixel is read."""

    @staticmethod
    def session(d, mode, params):
        with d.client(timeout=300) as c:
            final = c.capture(mode, params, process=False)
            assert final["state"] == "done", final
            return final["session"]

    def refused(self, c, method, params):
        with self.assertRaises(psfcam.RpcError) as e:
            c.call(method, params)
        self.assertEqual((e.exception.name, e.exception.data["limit"]), ("limit_exceeded", "max_job_bytes"),
                         e.exception)
        return e.exception

    def test_the_default_budget_admits_the_demo_session(self):
        d = Daemon(full_size=True).start()  # make demo's rig and its 1280 x 1024 camera, the default limits
        try:
            session = self.session(d, "sweep", {})
            with d.client(timeout=120) as c:
                # Admitted means queued: cancelled at once, as only the admission is tested here.
                job = c.call("pipeline.run", {"session": session})["job"]
                c.call("job.cancel", {"job": job})
                self.assertEqual(c.call("system.status")["state"], "idle")
        finally:
            d.cleanup()

    def test_a_small_budget_refuses_each_method_by_name_and_the_daemon_stays_up(self):
        d = Daemon(rig="sim-lcos", overrides={"limits": {"max_job_bytes": 1 << 20}}).start()
        try:
            session = self.session(d, "coded_pair", {"exposure_us": 2000})
            with d.client(timeout=60) as c:
                # 320 x 256 pair with 30 hypothesis maps: about 16 MB.
                e = self.refused(c, "pipeline.run", {"session": session, "params": {"blur_range": "1:12"}})
                self.assertGreater(e.data["bytes"], 1 << 20)
                self.assertEqual(e.data["session"], session)
                # 256 x 256 patterns (the largest) are 256 KiB each as float: the fifth passes 1 MiB.
                os.makedirs(os.path.join(d.data, "apertures"), exist_ok=True)
                with open(os.path.join(d.data, "apertures", "big.json"), "w") as f:
                    json.dump([[1] * 256] * 256, f)
                e = self.refused(c, "aperture.evaluate", {"patterns": ["circular"] + ["big"] * 4, "sigma": 0.005})
                self.assertEqual(e.data["field"], "params.patterns[4]")
                self.assertEqual(len(c.call("aperture.evaluate", {"patterns": ["big"] * 3,
                                                                   "sigma": 0.005})["results"]), 3)
                # An index.tif declaring 1500 x 1000 float pixels (6 MB), refused from its header.
                with open(os.path.join(d.data, "sessions", session, "index.tif"), "wb") as f:
                    f.write(tiff_declaring(1500, 1000))
                e = self.refused(c, "pipeline.refocus", {"session": session, "x": 1, "y": 1})
                self.assertEqual(e.data["counts"]["width"], 1500)
                # The runaway search of the unit tests: 8001 hypothesis maps.
                e = self.refused(c, "pipeline.run", {"session": session, "params": {
                    "blur_range": "-200:200", "coarse_step_px": 0.05}})
                self.assertEqual(e.data["counts"]["hypotheses"], 8001)
                self.assertEqual([j for j in c.call("job.list") if j["kind"] == "pipeline"], [])
                self.assertEqual(c.call("system.status")["state"], "idle")
            self.assertIsNone(d.proc.poll())
        finally:
            d.cleanup()


class ConfinedFiles(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.d = Daemon().start()
        cls.apertures = os.path.join(cls.d.data, "apertures")
        os.makedirs(cls.apertures, exist_ok=True)

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def evaluate_error(self, spec):
        with self.d.client() as c:
            with self.assertRaises(psfcam.RpcError) as e:
                c.call("aperture.evaluate", {"patterns": [spec], "sigma": 0.01})
        return e.exception

    def test_missing_and_not_allowed_files_give_the_same_error(self):
        secret = os.path.join(self.d.dir, "secret.png")
        with open(secret, "wb") as f:
            f.write(png_declaring(8, 8))
        os.symlink(secret, os.path.join(self.apertures, "link.png"))
        errors = {spec: self.evaluate_error(spec) for spec in
                  ("/etc/shadow", "/etc/passwd", secret, "/nonexistent/x.png", "link", "link.png",
                   os.path.join(self.apertures, "link.png"), "../secret", "no-such-pattern")}
        for spec, e in errors.items():
            self.assertEqual(e.name, "not_found", spec)
            self.assertEqual(e.data["field"], "params.patterns[0]")
            self.assertEqual(e.message.replace(spec, "SPEC"), errors["no-such-pattern"].message.replace(
                "no-such-pattern", "SPEC"), spec)
        # The same for capture patterns and aperture.upload.
        with self.d.client() as c:
            for spec in ("/etc/shadow", "/nonexistent"):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("aperture.upload", {"slot": 0, "pattern": spec})
                self.assertEqual(e.exception.name, "not_found")

    def test_a_pattern_in_the_data_dir_apertures_folder_is_used(self):
        with open(os.path.join(self.apertures, "mine.json"), "w") as f:
            json.dump({"pattern": [[1, 0, 1], [0, 1, 0], [1, 0, 1]]}, f)
        with self.d.client() as c:
            r = c.call("aperture.evaluate", {"patterns": ["mine", "circular"], "sigma": 0.01})
            self.assertEqual(r["results"][0]["size"], 3)
            r = c.call("aperture.evaluate", {"patterns": [os.path.join(self.apertures, "mine.json")], "sigma": 0.01})
            self.assertEqual(r["results"][0]["size"], 3)

    def test_fifos_do_not_block_the_socket_threads(self):
        for name in ("a.png", "b.png"):
            os.mkfifo(os.path.join(self.apertures, name))
        results = []

        def call(spec):
            try:
                with self.d.client(timeout=20) as c:
                    c.call("aperture.evaluate", {"patterns": [spec], "sigma": 0.01})
                results.append("answered")
            except psfcam.RpcError as e:
                results.append(e.name)
            except Exception as e:  # a time-out
                results.append(repr(e))

        threads = [threading.Thread(target=call, args=(s,)) for s in ("a.png", "b")]
        for t in threads:
            t.start()
        time.sleep(0.3)
        with self.d.client(timeout=5) as c:
            t0 = time.monotonic()
            self.assertIn("state", c.call("system.status"))
            self.assertLess(time.monotonic() - t0, 5)
        for t in threads:
            t.join(timeout=25)
        self.assertEqual(results, ["not_found", "not_found"])

    def test_image_headers_are_checked_before_decoding(self):
        for n in (16000, 60000):
            with open(os.path.join(self.apertures, f"huge{n}.png"), "wb") as f:
                f.write(png_declaring(n, n))
            before = rss_kib(self.d.proc.pid, "VmHWM")
            t0 = time.monotonic()
            e = self.evaluate_error(f"huge{n}")
            self.assertEqual((e.name, e.data["limit"]), ("limit_exceeded", "max_pattern_pixels"), e.message)
            self.assertLess(time.monotonic() - t0, 5)
            self.assertLess(rss_kib(self.d.proc.pid, "VmHWM") - before, 16 * 1024)

    def test_out_names_are_plain_names(self):
        with self.d.client() as c:
            for bad in ("", "\n", ".", "..", "a\0b", "a/b", "/etc/x", "-x", "x" * 65, "a b"):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("aperture.optimize", {"sigma": 0.01, "population": 10, "keep": 2, "generations": 1,
                                                 "out": bad})
                self.assertEqual((e.exception.name, e.exception.data["field"]), ("invalid_params", "params.out"), repr(bad))
            c.subscribe(["done"])
            job = c.call("aperture.optimize", {"sigma": 0.01, "population": 10, "keep": 2, "generations": 1,
                                               "out": "mine-1.0_a"})["job"]
            final = c.wait_job(job, timeout=120)
            self.assertEqual(final["state"], "done", final)
        self.assertTrue(os.path.isfile(os.path.join(self.apertures, "mine-1.0_a.json")))

    def test_a_symlinked_session_folder_is_refused(self):
        outside = os.path.join(self.d.dir, "outside")
        os.makedirs(outside)
        with open(os.path.join(outside, "shadow"), "w") as f:
            f.write("root:secret\n")
        with open(os.path.join(outside, "meta.json"), "w") as f:
            json.dump({"mode": "sweep", "status": "complete"}, f)
        os.symlink(outside, os.path.join(self.d.data, "sessions", "etc"))
        with self.d.client() as c:
            for method, params in (("session.read", {"session": "etc", "file": "shadow"}),
                                   ("session.describe", {"session": "etc"}),
                                   ("pipeline.run", {"session": "etc"})):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call(method, params)
                self.assertEqual((e.exception.name, e.exception.data["field"]), ("not_found", "params.session"), method)
                with self.assertRaises(psfcam.RpcError) as missing:
                    c.call(method, {**params, "session": "etd"})
                self.assertEqual(e.exception.message.replace("etc", "X"), missing.exception.message.replace("etd", "X"))
            self.assertNotIn("etc", [s["session"] for s in c.call("session.list")])
        self.assertEqual(sorted(os.listdir(outside)), ["meta.json", "shadow"])

    def test_a_symlink_inside_a_session_reads_like_a_missing_file(self):
        with self.d.client() as c:
            final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
            s = final["session"]
            os.symlink("/etc/passwd", os.path.join(self.d.data, "sessions", s, "passwd"))
            errors = []
            for f in ("passwd", "nothing"):
                with self.assertRaises(psfcam.RpcError) as e:
                    c.call("session.read", {"session": s, "file": f})
                errors.append((e.exception.name, e.exception.message.replace(f, "F")))
            self.assertEqual(errors[0], errors[1])
            self.assertEqual(errors[0][0], "not_found")


class FileModes(unittest.TestCase):
    def test_data_dir_is_0750_and_files_are_not_world_readable(self):
        old = os.umask(0o022)  # the daemon sets its own, whatever it is started with
        try:
            d = Daemon().start()
        finally:
            os.umask(old)
        try:
            with d.client() as c:
                final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
                self.assertEqual(final["state"], "done", final)
            self.assertEqual(stat.S_IMODE(os.stat(d.data).st_mode), 0o750)
            session = os.path.join(d.data, "sessions", final["session"])
            for path in (os.path.join(d.data, "sessions"), session):
                self.assertEqual(stat.S_IMODE(os.stat(path).st_mode), 0o750, path)
            for name in os.listdir(session):
                mode = stat.S_IMODE(os.stat(os.path.join(session, name)).st_mode)
                self.assertEqual(mode & 0o027, 0, (name, oct(mode)))
        finally:
            d.cleanup()


def dangle_last_next_offset(path):
    """Points the next-page offset of the last page past the end of the file, as a page whose
    directory never reached the disk leaves it (BigTIFF as the appender writes, little-endian)."""
    with open(path, "r+b") as f:
        head = f.read(16)
        assert head[:2] == b"II" and struct.unpack("<H", head[2:4])[0] == 43, "expected a little-endian BigTIFF"
        off = struct.unpack("<Q", head[8:16])[0]
        while True:
            f.seek(off)
            n = struct.unpack("<Q", f.read(8))[0]
            f.seek(off + 8 + 20 * n)
            nxt = struct.unpack("<Q", f.read(8))[0]
            if nxt == 0:
                f.seek(off + 8 + 20 * n)
                f.write(struct.pack("<Q", os.path.getsize(path) + 65536))
                return
            off = nxt


class TruthfulRecords(unittest.TestCase):
    def test_a_recovered_frames_tif_is_valid_for_tifffile_and_libtiff(self):
        d = Daemon().start()
        try:
            with d.client() as c:
                final = c.capture("sweep", {"z_min_m": 0.4}, process=False)
                self.assertEqual(final["state"], "done", final)
            s = final["session"]
            d.stop()
            # As a capture cut off while a page's directory was being written leaves it: meta.json
            # still capturing, frames.tif.partial whose last page points at a directory that is not there.
            folder = os.path.join(d.data, "sessions", s)
            with open(os.path.join(folder, "meta.json")) as f:
                meta = json.load(f)
            frames = meta["frames"]
            meta["status"], meta["frames"] = "capturing", []
            with open(os.path.join(folder, "meta.json"), "w") as f:
                json.dump(meta, f)
            with open(os.path.join(folder, "frames.jsonl.partial"), "w") as f:
                for r in frames:
                    f.write(json.dumps(r) + "\n")
            tif = os.path.join(folder, "frames.tif")
            os.rename(tif, tif + ".partial")
            dangle_last_next_offset(tif + ".partial")
            self.assertTrue(tifffile_warnings(tif + ".partial")[1] or tiffinfo_messages(tif + ".partial")[1],
                            "the doctored file should make a reader complain")
            d.start()
            with d.client() as c:
                meta = c.call("session.describe", {"session": s})["meta"]
            self.assertEqual(meta["status"], "incomplete", meta["status_reason"])
            self.assertEqual(len(meta["frames"]), len(frames))
            self.assertEqual(tifffile_warnings(tif), (len(frames), []))
            self.assertEqual(tiffinfo_messages(tif), (len(frames), ""))
        finally:
            d.cleanup()

    def test_a_pipeline_failure_marks_the_session_failed_and_keeps_its_frames(self):
        d = Daemon().start()
        try:
            with d.client() as c:
                final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
                s = final["session"]
                tif = os.path.join(d.data, "sessions", s, "frames.tif")
                size = os.path.getsize(tif)
                # An unreadable stack (here: cut to its header) makes the pipeline fail.
                os.rename(tif, tif + ".good")
                with open(tif + ".good", "rb") as src, open(tif, "wb") as dst:
                    dst.write(src.read(64))
                c.subscribe(["done", "warning"])
                job = c.call("pipeline.run", {"session": s, "params": {"blur_range": "1:20"}})["job"]
                st = c.wait_job(job, timeout=120)
                self.assertEqual(st["state"], "failed", st)
                self.assertEqual(st["error"]["data"]["session"], s)
                meta = c.call("session.describe", {"session": s})["meta"]
                self.assertEqual((meta["status"], meta["capture_status"]), ("failed", "complete"), meta["status_reason"])
                self.assertIn("processing failed", meta["status_reason"])
                self.assertEqual(len(meta["frames"]), 2)
                # The frames are back: a successful run gives the capture's status back.
                os.replace(tif + ".good", tif)
                self.assertEqual(os.path.getsize(tif), size)
                job = c.call("pipeline.run", {"session": s, "params": {"blur_range": "1:20"}})["job"]
                st = c.wait_job(job, timeout=300)
                self.assertEqual(st["state"], "done", st)
                self.assertEqual(c.call("session.describe", {"session": s})["meta"]["status"], "complete")
        finally:
            d.cleanup()

    def test_cancel_during_processing_is_cancelled(self):
        # A larger sensor so the sweep pipeline runs long enough to be cancelled part-way.
        d = Daemon(rig=small_rig("sim-voicecoil", 960, 768)).start()
        try:
            with d.client() as c:
                c.subscribe(["state", "done"])
                job = c.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}})["job"]
                d.wait_state(c, ["processing"], timeout=120)
                self.assertTrue(c.call("job.cancel", {"job": job})["cancelled"])
                st = c.wait_job(job, timeout=120)
                self.assertEqual(st["state"], "cancelled", st)
                meta = c.call("session.describe", {"session": st["session"]})["meta"]
                # The cancel is recorded, and the capture keeps its own verdict (complete, or
                # incomplete with its slots' reasons when a loaded machine cost it a slot).
                self.assertEqual(meta["status"], "cancelled", meta["status_reason"])
                bad = [sl for sl in meta["slots"] if not sl["ok"]]
                self.assertEqual(meta["capture_status"], "incomplete" if bad else "complete", bad)
                self.assertGreater(len(meta["frames"]), 0)
                self.assertEqual(d.wait_state(c, ["idle"], timeout=30)["state"], "idle")
        finally:
            d.cleanup()



class OutputFailure(unittest.TestCase):
    """The sweep writes its result files side by side; one that cannot be written is named in the
    error, the others are still written whole, and no report claims a finished run."""

    def test_an_output_that_cannot_be_written_is_named_and_the_rest_are_written(self):
        with tempfile.TemporaryDirectory() as tmp:
            session = os.path.join(tmp, "s")
            subprocess.run([PSFCAM, "-q", "simulate", "staircase", "--mode", "sweep", "--out", session, *SIM_SETS],
                           check=True, capture_output=True, timeout=120)
            out = os.path.join(tmp, "out")
            os.makedirs(os.path.join(out, "index.tif", "occupied"))  # a folder where the index should go
            r = subprocess.run([PSFCAM, "-q", "process", "sweep", "--input", session, "--out", out],
                               capture_output=True, text=True, timeout=120)
            self.assertNotEqual(r.returncode, 0)
            self.assertIn("index.tif", r.stderr)
            self.assertFalse(os.path.exists(os.path.join(out, "report.json")))
            for name in ("allfocus.tif", "confidence.tif", "allfocus.png", "index.png", "confidence.png"):
                self.assertGreater(os.path.getsize(os.path.join(out, name)), 0, name)
            self.assertEqual(tiffinfo_messages(os.path.join(out, "allfocus.tif")), (1, ""))

if __name__ == "__main__":
    unittest.main()
