"""psfcamd's viewer server without a browser: the REST view, the WebSocket's JSON-RPC (same
methods, validation, limits and authorisation as the socket) and the refused requests."""

import http.client
import json
import os
import socket
import shutil
import subprocess
import tempfile
import unittest

import websocket  # Debian python3-websocket

from daemon_fixture import PSFCAM, PSFCAMD, Daemon, small_rig

TOKEN = "0123456789abcdef-viewer"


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


class ViewCommand(unittest.TestCase):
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
            finally:
                p.terminate()
                _, err = p.communicate(timeout=10)
                self.assertEqual(p.returncode, 0, err)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def test_a_folder_without_meta_is_a_usage_error(self):
        r = subprocess.run([PSFCAM, "view", "/nonexistent", "--no-open", "--for", "1"], capture_output=True, text=True)
        self.assertEqual(r.returncode, 2)
        self.assertIn("SESSION", r.stderr)


if __name__ == "__main__":
    unittest.main()
