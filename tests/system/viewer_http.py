"""psfcamd's viewer server without a browser: the REST view, the WebSocket's JSON-RPC (same
methods, validation, limits and authorisation as the socket) and the refused requests."""

import http.client
import json
import os
import random
import signal
import socket
import shutil
import subprocess
import tempfile
import threading
import time
import unittest

import websocket  # Debian python3-websocket

from daemon_fixture import BUILD, PSFCAM, PSFCAMD, SOURCE, Daemon, small_rig

TOKEN = "0123456789abcdef-viewer"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The build's copy of the reference charts (docs/results/charts.json, laid out by web/CMakeLists.txt).
BUILD_CHARTS = os.path.join(BUILD, "share", "psfcam", "charts")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http_get(port, path, headers=None, method="GET"):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request(method, path, headers=headers or {})
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, dict(r.getheaders()), body


class Ws:
    """One WebSocket JSON-RPC connection to the viewer."""

    def __init__(self, port, origin=None):
        self.ws = websocket.create_connection(f"ws://127.0.0.1:{port}/ws", timeout=20,
                                              origin=origin or f"http://127.0.0.1:{port}")
        self.next_id = 1

    def call(self, method, params=None):
        rid = self.next_id
        self.next_id += 1
        self.ws.send(json.dumps({"jsonrpc": "2.0", "id": rid, "method": method, "params": params or {}}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == rid:
                return msg

    def close(self):
        self.ws.close()


class ViewerWithToken(unittest.TestCase):
    """tcp.token set: every WebSocket is read-only until system.hello carries the token."""

    @classmethod
    def setUpClass(cls):
        cls.port = free_port()
        cls.d = Daemon(overrides={"http": {"enabled": True, "listen": f"127.0.0.1:{cls.port}"},
                                  "tcp": {"token": TOKEN}, "limits": {"max_message_bytes": 4096}}).start()

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def test_read_only_methods_need_no_token(self):
        ws = Ws(self.port)
        try:
            self.assertIn("result", ws.call("system.status"))
            self.assertIn("result", ws.call("session.list", {"limit": 5}))
            self.assertIn("result", ws.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": 0.5}}))
        finally:
            ws.close()

    def test_state_changing_methods_are_refused_without_the_token(self):
        ws = Ws(self.port)
        try:
            for method, params in (("capture.start", {"mode": "sweep"}), ("capture.abort", {}),
                                   ("device.set", {"name": "camera", "settings": {}}), ("system.shutdown", {})):
                r = ws.call(method, params)
                self.assertEqual(r["error"]["code"], -32005, method)
                self.assertEqual(r["error"]["data"]["field"], "params.token", method)
            self.assertEqual(ws.call("system.hello", {"token": "wrong-token-wrong-token"})["error"]["code"], -32005)
            self.assertIn("result", ws.call("system.hello", {"token": TOKEN, "client": "test"}))
            r = ws.call("capture.abort")
            self.assertIn("result", r, r)
        finally:
            ws.close()
        self.assertIsNone(self.d.proc.poll(), "the daemon must still run")

    def test_schema_validation_is_the_sockets(self):
        ws = Ws(self.port)
        try:
            r = ws.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": -1}})
            self.assertEqual(r["error"]["code"], -32602)
            self.assertIn("z_min_m", r["error"]["data"]["field"])
            self.assertEqual(ws.call("no.such")["error"]["code"], -32601)
        finally:
            ws.close()

    def test_a_message_over_max_message_bytes_closes_the_websocket(self):
        ws = Ws(self.port)
        try:
            # Just under the limit is answered (an invalid request, but read and parsed)...
            ws.ws.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "system.status", "pad": "x" * 3900}))
            self.assertEqual(json.loads(ws.ws.recv())["id"], 1)
            # ...over it, the connection is closed with 1009 (message too big).
            ws.ws.send(json.dumps({"jsonrpc": "2.0", "id": 2, "method": "system.status", "pad": "x" * 5000}))
            frame = ws.ws.recv_frame()
            self.assertEqual(frame.opcode, websocket.ABNF.OPCODE_CLOSE)
            self.assertEqual(int.from_bytes(frame.data[:2], "big"), 1009)
        finally:
            ws.close()
        self.assertIn("result", Ws(self.port).call("system.status"))

    def test_a_cross_origin_websocket_is_refused(self):
        with self.assertRaises(websocket.WebSocketBadStatusException) as e:
            Ws(self.port, origin="http://evil.example")
        self.assertEqual(e.exception.status_code, 403)

    def test_rest_refuses_traversal_and_writes_and_sends_no_cors(self):
        for path in ("/../etc/passwd", "/api/sessions/..%2f..%2fetc", "/api/sessions/x/files/..%2fmeta.json"):
            status, _, body = http_get(self.port, path)
            self.assertEqual(status, 400, path)
            self.assertEqual(json.loads(body)["error"]["field"], "path")
        status, headers, _ = http_get(self.port, "/api/sessions", {"Origin": "http://evil.example"})
        self.assertEqual(status, 200)
        self.assertFalse(any(h.lower().startswith("access-control") for h in headers))
        for method in ("OPTIONS", "POST", "DELETE"):
            self.assertEqual(http_get(self.port, "/api/sessions", method=method)[0], 405, method)
        self.assertEqual(http_get(self.port, "/api/sessions?" + "a" * 20000)[0], 431)

    def test_info_says_a_token_is_required(self):
        status, _, body = http_get(self.port, "/api/info")
        self.assertEqual(status, 200)
        self.assertTrue(json.loads(body)["token_required"])


class ViewerBind(unittest.TestCase):
    def run_daemon(self, listen, token):
        d = Daemon(overrides={"http": {"enabled": True, "listen": listen}, "tcp": {"token": token}})
        try:
            return subprocess.run([PSFCAMD, "--config", d.config_path], capture_output=True, text=True, timeout=30)
        finally:
            d.cleanup()

    def test_a_bind_beyond_loopback_without_a_token_is_refused(self):
        r = self.run_daemon("0.0.0.0:1", "")
        self.assertEqual(r.returncode, 2, r.stderr)
        self.assertIn("http.listen", r.stderr)
        self.assertIn("tcp.token", r.stderr)

    def test_http_is_off_by_default(self):
        d = Daemon().start()
        try:
            with open(d.config_path) as f:
                self.assertNotIn("http", json.load(f))
            self.assertNotIn("viewer on", d.read_log())
        finally:
            d.cleanup()


class ViewerEvents(unittest.TestCase):
    """No token configured, loopback: the WebSocket has the socket's rights and gets its events."""

    def test_a_capture_started_over_the_websocket_streams_its_events(self):
        port = free_port()
        d = Daemon(overrides={"http": {"enabled": True, "listen": f"127.0.0.1:{port}"}}).start()
        try:
            ws = Ws(port)
            self.assertIn("result", ws.call("events.subscribe", {"events": ["frame", "done"]}))
            r = ws.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.5, "z_max_m": 2.0}, "process": False})
            self.assertIn("result", r, r)
            job, frames, done = r["result"]["job"], 0, None
            while done is None:
                msg = json.loads(ws.ws.recv())
                if msg.get("method") == "event.frame":
                    frames += 1
                    session = msg["params"]["session"]
                    status, headers, _ = http_get(port, f"/api/sessions/{session}/frames/{msg['params']['index']}.png?scale=2")
                    self.assertEqual(status, 200)
                    self.assertEqual(headers["Content-Type"], "image/png")
                elif msg.get("method") == "event.done" and msg["params"]["job"] == job:
                    done = msg["params"]
            self.assertEqual(done["state"], "done", done)
            self.assertGreater(frames, 2)
            ws.close()
        finally:
            d.cleanup()


def chart_index():
    with open(os.path.join(SOURCE, "docs", "results", "charts.json")) as f:
        return json.load(f)


def hostile_charts_folder(tmp):
    """A charts folder with the build's charts and, beside them, what must not be served: a symlink to
    a PNG outside the folder, a text file, a non-PNG named .png, a folder named .png."""
    charts = os.path.join(tmp, "charts")
    shutil.copytree(BUILD_CHARTS, charts)
    outside = os.path.join(tmp, "outside.png")
    shutil.copyfile(os.path.join(charts, "calibration.png"), outside)
    os.symlink(outside, os.path.join(charts, "link.png"))
    with open(os.path.join(charts, "notes.txt"), "w") as f:
        f.write("not a chart\n")
    with open(os.path.join(charts, "fake.png"), "w") as f:
        f.write("not a png\n")
    os.mkdir(os.path.join(charts, "folder.png"))
    return charts


class ChartChecks:
    """The reference charts on a running viewer (self.port)."""

    def check_the_list_has_every_group_with_captions(self):
        status, headers, body = http_get(self.port, "/api/charts")
        self.assertEqual(status, 200)
        self.assertEqual(headers["Content-Type"], "application/json")
        listing = json.loads(body)
        index = chart_index()
        self.assertEqual([c["name"] for c in listing["charts"]], [c["name"] for c in index["charts"]])
        groups = {c["group"] for c in listing["charts"]}
        for group in ("speed-accuracy", "breakdown", "calibration"):
            self.assertIn(group, groups)
        self.assertEqual([g["group"] for g in listing["groups"]], [g["group"] for g in index["groups"]])
        for c in listing["charts"]:
            self.assertTrue(c["caption"] and c["title"] and c["mode"], c)
            self.assertEqual(c["url"], f"/api/charts/{c['name']}.png")
        return listing

    def check_a_chart_is_served_as_png(self):
        for c in chart_index()["charts"][:3]:
            status, headers, body = http_get(self.port, f"/api/charts/{c['name']}.png")
            self.assertEqual(status, 200, c["name"])
            self.assertEqual(headers["Content-Type"], "image/png")
            self.assertEqual(headers["X-Content-Type-Options"], "nosniff")
            with open(os.path.join(SOURCE, "docs", "results", c["source"]), "rb") as f:
                self.assertEqual(body, f.read(), c["source"])
            self.assertTrue(body.startswith(PNG_SIGNATURE))

    def check_refused_as_not_found(self, extra=()):
        status, _, missing = http_get(self.port, "/api/charts/no-such-chart.png")
        self.assertEqual(status, 404)
        self.assertEqual(json.loads(missing)["error"]["status"], 404)
        for path in ("/api/charts/../sessions", "/api/charts/..%2f..%2fetc%2fpasswd", "/api/charts/%2e%2e/index.json",
                     "/api/charts/index.json", "/api/charts/calibration", "/api/charts/CALIBRATION.png",
                     "/api/charts/sub/calibration.png", "/api/charts/..\\calibration.png") + tuple(extra):
            status, headers, body = http_get(self.port, path)
            self.assertEqual((status, body), (404, missing), path)
            self.assertEqual(headers["Content-Type"], "application/json", path)


class ViewerCharts(unittest.TestCase, ChartChecks):
    """psfcamd's reference charts: from the build's folder by default, from http.charts_dir when set."""

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp(prefix="psfcam-charts-")
        cls.port = free_port()
        cls.d = Daemon(overrides={"http": {"enabled": True, "listen": f"127.0.0.1:{cls.port}"}}).start()

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()
        shutil.rmtree(cls.tmp, ignore_errors=True)

    def test_the_list_has_every_group_with_captions(self):
        self.check_the_list_has_every_group_with_captions()

    def test_a_chart_is_served_as_png(self):
        self.check_a_chart_is_served_as_png()

    def test_traversal_and_other_names_are_not_found(self):
        self.check_refused_as_not_found()

    def test_a_symlink_a_non_png_and_a_folder_are_not_found_and_not_listed(self):
        port = free_port()
        charts = hostile_charts_folder(self.tmp)
        d = Daemon(overrides={"http": {"enabled": True, "listen": f"127.0.0.1:{port}", "charts_dir": charts}}).start()
        try:
            saved, self.port = self.port, port
            try:
                listing = self.check_the_list_has_every_group_with_captions()
                self.check_refused_as_not_found(("/api/charts/link.png", "/api/charts/fake.png",
                                                 "/api/charts/folder.png", "/api/charts/notes.txt"))
                # The symlink's target itself is a good PNG: it is the link that is refused.
                self.assertTrue(os.path.isfile(os.path.realpath(os.path.join(charts, "link.png"))))
                self.assertEqual(http_get(port, "/api/charts/calibration.png")[0], 200)
            finally:
                self.port = saved
            self.assertFalse({"link", "fake", "folder", "notes"} & {c["name"] for c in listing["charts"]})
        finally:
            d.cleanup()

    def test_a_charts_dir_that_is_not_a_folder_is_a_config_error(self):
        d = Daemon(overrides={"http": {"enabled": True, "listen": "127.0.0.1:1",
                                       "charts_dir": os.path.join(self.tmp, "nonexistent")}})
        try:
            r = subprocess.run([PSFCAMD, "--config", d.config_path], capture_output=True, text=True, timeout=30)
        finally:
            d.cleanup()
        self.assertEqual(r.returncode, 2, r.stderr)
        self.assertIn("http.charts_dir", r.stderr)


def hammer(port, paths, stop):
    """Requests until `stop` is set: keep-alive GETs (some replies left unread), WebSocket upgrades
    (refused by `psfcam view`) and requests abandoned half-sent."""
    rng = random.Random()
    while not stop.is_set():
        try:
            roll = rng.random()
            if roll < 0.15:
                with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
                    s.sendall(b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                              b"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n")
                continue
            if roll < 0.25:
                with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
                    s.sendall(b"GET /api/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\n")
                continue
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            for _ in range(rng.randint(1, 4)):
                c.request("GET", rng.choice(paths))
                r = c.getresponse()
                if rng.random() < 0.1:
                    break
                r.read()
            c.close()
        except (OSError, http.client.HTTPException):
            pass  # the server going away mid-request is what this provokes


class ViewCommand(unittest.TestCase, ChartChecks):
    """`psfcam view SESSION`: the same page and REST view for one folder, no WebSocket."""

    def test_serves_the_one_session_folder(self):
        tmp = tempfile.mkdtemp(prefix="psfcam-view-")
        try:
            rig = os.path.join(tmp, "rig.json")
            with open(rig, "w") as f:
                json.dump(small_rig("sim-voicecoil", 160, 128), f)
            session = os.path.join(tmp, "sweep-1")
            subprocess.run([PSFCAM, "--quiet", "simulate", "plane", "--mode", "sweep", "--rig", rig, "--out", session],
                           check=True, capture_output=True, timeout=120)
            p = subprocess.Popen([PSFCAM, "--json", "view", session, "--no-open", "--for", "60"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                url = json.loads(p.stdout.readline())["url"]
                self.assertTrue(url.startswith("http://127.0.0.1:"), url)
                self.assertTrue(url.endswith("#session=sweep-1"), url)
                port = int(url.split(":")[2].split("/")[0])
                status, _, body = http_get(port, "/api/info")
                self.assertEqual(json.loads(body)["only_session"], "sweep-1")
                self.assertFalse(json.loads(body)["websocket"])
                self.assertEqual([s["session"] for s in json.loads(http_get(port, "/api/sessions")[2])], ["sweep-1"])
                self.assertEqual(http_get(port, "/")[0], 200)
                self.assertEqual(http_get(port, "/api/sessions/sweep-1/frames/0.png")[0], 200)
                with self.assertRaises(websocket.WebSocketBadStatusException):
                    Ws(port)
                # The same reference charts as psfcamd, from the build's folder by default.
                self.port = port
                self.check_the_list_has_every_group_with_captions()
                self.check_a_chart_is_served_as_png()
                self.check_refused_as_not_found()
            finally:
                p.terminate()
                _, err = p.communicate(timeout=10)
                self.assertEqual(p.returncode, 0, err)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def test_charts_from_another_folder_refuse_a_symlink_and_a_non_png(self):
        tmp = tempfile.mkdtemp(prefix="psfcam-view-")
        try:
            charts = hostile_charts_folder(tmp)
            session = os.path.join(tmp, "s")
            os.mkdir(session)
            with open(os.path.join(session, "meta.json"), "w") as f:
                json.dump({"mode": "sweep", "status": "complete", "frames": []}, f)
            p = subprocess.Popen([PSFCAM, "--json", "view", session, "--no-open", "--for", "60", "--charts", charts],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                self.port = int(json.loads(p.stdout.readline())["url"].split(":")[2].split("/")[0])
                self.check_the_list_has_every_group_with_captions()
                self.check_refused_as_not_found(("/api/charts/link.png", "/api/charts/fake.png",
                                                 "/api/charts/folder.png", "/api/charts/notes.txt"))
            finally:
                p.terminate()
                _, err = p.communicate(timeout=10)
                self.assertEqual(p.returncode, 0, err)
            r = subprocess.run([PSFCAM, "view", session, "--no-open", "--for", "1", "--charts",
                                os.path.join(tmp, "nonexistent")], capture_output=True, text=True, timeout=30)
            self.assertEqual(r.returncode, 2, r.stderr)
            self.assertIn("--charts", r.stderr)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def test_stops_cleanly_on_sigterm_under_load(self):
        """SIGTERM at a random moment while six clients make requests: exit code 0 every time."""
        tmp = tempfile.mkdtemp(prefix="psfcam-view-")
        try:
            rig = os.path.join(tmp, "rig.json")
            with open(rig, "w") as f:
                json.dump(small_rig("sim-voicecoil", 160, 128), f)
            session = os.path.join(tmp, "sweep-1")
            subprocess.run([PSFCAM, "--quiet", "simulate", "plane", "--mode", "sweep", "--rig", rig, "--out", session],
                           check=True, capture_output=True, timeout=120)
            paths = ["/", "/app.js", "/api/info", "/api/sessions", "/api/sessions/sweep-1",
                     "/api/sessions/sweep-1/frames/0.png", "/api/sessions/sweep-1/frames/1.tif?scale=2",
                     "/api/charts", "/api/charts/frontier-sweep.png", "/api/charts/../x", "/nothing"]
            for i in range(int(os.environ.get("PSFCAM_VIEW_STOPS", "12"))):
                p = subprocess.Popen([PSFCAM, "--json", "view", session, "--no-open", "--for", "60"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                stop = threading.Event()
                clients = []
                try:
                    port = int(json.loads(p.stdout.readline())["url"].split(":")[2].split("/")[0])
                    clients = [threading.Thread(target=hammer, args=(port, paths, stop)) for _ in range(6)]
                    for t in clients:
                        t.start()
                    time.sleep(random.uniform(0.05, 0.4))
                    p.send_signal(signal.SIGTERM)
                    _, err = p.communicate(timeout=30)
                finally:
                    stop.set()
                    for t in clients:
                        t.join()
                    if p.poll() is None:
                        p.kill()
                        p.communicate()
                self.assertEqual(p.returncode, 0, f"stop {i}: {err}")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def test_a_folder_without_meta_is_a_usage_error(self):
        r = subprocess.run([PSFCAM, "view", "/nonexistent", "--no-open", "--for", "1"], capture_output=True, text=True)
        self.assertEqual(r.returncode, 2)
        self.assertIn("SESSION", r.stderr)


if __name__ == "__main__":
    unittest.main()
