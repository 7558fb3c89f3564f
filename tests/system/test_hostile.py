"""psfcamd against hostile and careless clients: every probe gets a clear error or a clean disconnect,
the daemon stays up, other clients keep being answered, and memory comes back (docs/security.md).

Timeouts are configured short (fractions of a second) so the suite stays fast; the defaults a user
gets are checked by the config unit tests and stated in docs/security.md.
"""

import base64
import json
import os
import socket
import threading
import time
import unittest

import psfcam
from daemon_fixture import Daemon, DaemonTestCase, wait_until

TOKEN = "hostile-suite-token-0123456789"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def deep_request(depth, rid=1):
    """The reported crash: params nesting `depth` arrays, under the 1 MiB message limit."""
    return ('{"jsonrpc":"2.0","id":%d,"method":"x","params":{"a":' % rid + "[" * depth + "]" * depth + "}}\n").encode()


def request(method, params=None, rid=1):
    return (json.dumps({"jsonrpc": "2.0", "id": rid, "method": method, "params": params or {}}) + "\n").encode()


def unix_conn(d, timeout=10.0):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    s.connect(d.sock)
    return s


def tcp_conn(port, timeout=10.0):
    return socket.create_connection(("127.0.0.1", port), timeout=timeout)


def read_lines(s, count=1, timeout=10.0):
    """Reads up to `count` reply lines; stops early at EOF. Returns (lines, eof)."""
    buf = b""
    deadline = time.monotonic() + timeout
    while buf.count(b"\n") < count and time.monotonic() < deadline:
        s.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = s.recv(65536)
        except socket.timeout:
            break
        except ConnectionResetError:
            return [json.loads(l) for l in buf.split(b"\n") if l.strip()], True
        if not chunk:
            return [json.loads(l) for l in buf.split(b"\n") if l.strip()], True
        buf += chunk
    return [json.loads(l) for l in buf.split(b"\n")[:count] if l.strip()], False


def wait_eof(s, timeout):
    """Reads until the daemon closes the connection; returns (lines read, seconds waited)."""
    t0 = time.monotonic()
    lines, eof = read_lines(s, count=10**6, timeout=timeout)
    if not eof:
        raise AssertionError(f"the daemon did not close the connection within {timeout} s")
    return lines, time.monotonic() - t0


def rss_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS")


def status(d):
    with d.client(timeout=10) as c:
        return c.call("system.status")


class TcpDaemonTestCase(DaemonTestCase):
    """One psfcamd for the class with TCP on a free loopback port and the token."""

    @classmethod
    def setUpClass(cls):
        cls.port = free_port()
        cls.d = Daemon(overrides={"tcp": {"enabled": True, "listen": f"127.0.0.1:{cls.port}", "token": TOKEN}}).start()


class ParsingLimits(TcpDaemonTestCase):
    def test_the_reported_deep_request_gets_max_depth_and_the_daemon_stays_up(self):
        line = deep_request(140000)
        self.assertLess(len(line), 1 << 20)
        s = unix_conn(self.d)
        s.sendall(line)
        (reply,), _ = read_lines(s)
        self.assertEqual(reply["id"], 1)
        self.assertEqual(reply["error"]["data"]["name"], "limit_exceeded")
        self.assertEqual(reply["error"]["data"]["limit"], "max_depth")
        self.assertEqual(reply["error"]["data"]["value"], 64)
        # The same connection still works.
        s.sendall(request("system.status", rid=2))
        (reply,), _ = read_lines(s)
        self.assertEqual(reply["id"], 2)
        s.close()
        self.assertIsNone(self.d.proc.poll())

    def test_before_authentication_tcp_lines_are_held_to_hello_size(self):
        s = tcp_conn(self.port)
        s.sendall(deep_request(140000))
        (reply,), _ = read_lines(s)
        self.assertEqual(reply["error"]["data"]["limit"], "max_message_bytes")
        self.assertEqual(reply["error"]["data"]["value"], 16384)
        s.sendall(request("system.status", rid=3))
        (reply,), _ = read_lines(s)
        self.assertEqual(reply["error"]["data"]["name"], "unauthorized")
        s.sendall(request("system.hello", {"token": TOKEN}, rid=4))
        (reply,), _ = read_lines(s)
        self.assertIn("protocol", reply["result"])
        # Authenticated, the connection takes requests up to max_message_bytes again.
        s.sendall(deep_request(140000, rid=5))
        (reply,), _ = read_lines(s)
        self.assertEqual((reply["id"], reply["error"]["data"]["limit"]), (5, "max_depth"))
        s.close()

    def test_keys_array_length_and_string_length_are_limited_by_name(self):
        many_keys = "{" + ",".join(f'"k{i}":0' for i in range(10001)) + "}"
        long_array = "[" + ",".join("0" for _ in range(100001)) + "]"
        long_string = '"' + "a" * 65537 + '"'
        cases = [(many_keys, "max_keys"), ('{"a":' + long_array + "}", "max_array_length"),
                 ('{"a":' + long_string + "}", "max_string_bytes")]
        s = unix_conn(self.d)
        for i, (params, limit) in enumerate(cases):
            s.sendall(('{"jsonrpc":"2.0","id":%d,"method":"system.status","params":%s}\n' % (i, params)).encode())
            (reply,), _ = read_lines(s)
            self.assertEqual(reply["id"], i)
            self.assertEqual(reply["error"]["data"]["name"], "limit_exceeded", limit)
            self.assertEqual(reply["error"]["data"]["limit"], limit)
        s.close()
        self.assertIsNone(self.d.proc.poll())

    def test_the_python_client_gets_the_size_error_of_its_own_oversized_call_at_once(self):
        # A line over max_message_bytes is answered with a null id (the id was never read); the
        # client takes it as its call's error instead of waiting for its own id until the timeout.
        with self.d.client(timeout=30) as c:
            with self.assertRaises(psfcam.RpcError) as e:  # not the client's "no reply" timeout
                c.call("system.status", {"pad": "x" * (2 << 20)})
            self.assertEqual(e.exception.data["limit"], "max_message_bytes")
            self.assertIn("state", c.call("system.status"))


def capture_session(d):
    """A small coded-pair session whose frames.tif is longer than one session.read chunk."""
    with d.client(timeout=120) as c:
        final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
        assert final["state"] == "done", final
        files = {f["name"]: f for f in c.call("session.describe", {"session": final["session"]})["files"]}
        assert files["frames.tif"]["bytes"] > 262144, files
        return final["session"]


class BackPressure(unittest.TestCase):
    def test_a_client_that_never_reads_is_dropped_and_its_memory_released(self):
        d = Daemon().start()  # the default budget, 16 MiB
        try:
            session = capture_session(d)
            read = request("session.read", {"session": session, "file": "frames.tif"})
            with d.client() as c:  # warm the read path, so the baseline includes its steady state
                for _ in range(20):
                    c.call("session.read", {"session": session, "file": "frames.tif"})
            time.sleep(0.5)
            baseline = rss_kb(d.proc.pid)
            hostile = unix_conn(d)
            hostile.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            payload = read * 1500

            def flood():
                try:
                    hostile.sendall(payload)
                except OSError:
                    pass  # the daemon hung up mid-flood

            t = threading.Thread(target=flood, daemon=True)
            t.start()
            latencies = []
            with d.client(timeout=10) as c:
                deadline = time.monotonic() + 60
                while status(d)["counters"].get("clients_dropped", 0) < 1:
                    self.assertLess(time.monotonic(), deadline, "the never-reading client was not dropped (RSS %d MiB "
                                    "above the baseline)" % ((rss_kb(d.proc.pid) - baseline) // 1024))
                    t0 = time.monotonic()
                    c.call("system.status")
                    latencies.append(time.monotonic() - t0)
            t.join(10)
            hostile.close()
            self.assertIn("max_client_queue_bytes", d.read_log())
            time.sleep(0.5)
            after = rss_kb(d.proc.pid)
            # 1500 unread 350 kB replies are about 0.5 GB. With the budget at most 16 MiB plus the reply
            # in flight is queued, and the heap is trimmed when it is released; 32 MiB leaves room
            # for the heap's fragmentation around what stays live.
            print(f"\nRSS baseline {baseline / 1024:.0f} MiB, after the dropped client {after / 1024:.0f} MiB; "
                  f"system.status during the flood: {len(latencies)} calls, max {max(latencies or [0]) * 1000:.1f} ms")
            self.assertLess(after - baseline, 32 * 1024, (baseline, after))
            self.assertLess(max(latencies), 1.0)
            with d.client() as c:
                self.assertEqual(len(base64.b64decode(
                    c.call("session.read", {"session": session, "file": "frames.tif", "length": 1000})["data"])), 1000)
        finally:
            d.cleanup()

    def test_max_pending_events_caps_the_events_queued_for_a_slow_reader(self):
        d = Daemon(overrides={"limits": {"max_pending_events": 16}}).start()
        try:
            session = capture_session(d)
            slow = unix_conn(d)
            slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            # Two unread 350 kB replies fill the socket buffers, so the events that follow queue
            # in the daemon.
            slow.sendall(request("events.subscribe", {}, rid=1) +
                         request("session.read", {"session": session, "file": "frames.tif"}, rid=2) * 2)
            with d.client(timeout=120) as c:
                before = c.call("system.status")["counters"]["events_dropped"]
                final = c.capture("sweep", {"z_min_m": 0.4}, process=False)
                self.assertEqual(final["state"], "done", final)
                st = c.call("system.status")["counters"]
            self.assertGreater(st["events_dropped"], before, "a slow reader kept more than max_pending_events")
            self.assertEqual(st["clients_dropped"], 0, "the slow reader stayed under its byte budget")
            slow.close()
        finally:
            d.cleanup()


class TcpDefaults(TcpDaemonTestCase):
    """TCP with the default limits a user gets (4 unauthenticated of 16 TCP slots, 5 s to authenticate)."""

    def test_64_unauthenticated_tcp_connections_do_not_lock_out_local_users(self):
        conns = []
        try:
            refused = 0
            for _ in range(64):
                conns.append(tcp_conn(self.port))
            for s in conns:
                lines, _ = read_lines(s, timeout=0.05)
                if lines and lines[0]["error"]["data"]["limit"] == "tcp.max_unauthenticated":
                    refused += 1
            self.assertGreaterEqual(refused, 56)  # 4 are admitted; a slow loop may see one time out
            self.assertLessEqual(refused, 60)
            for _ in range(5):
                self.assertIn("state", status(self.d))
        finally:
            for s in conns:
                s.close()
        # An authenticated TCP client still gets in once the squatters are gone.
        wait_until(lambda: status(self.d)["clients"] <= 1, 10, "squatters released")
        with psfcam.Client(f"tcp:127.0.0.1:{self.port}", token=TOKEN, timeout=10) as c:
            self.assertIn("state", c.call("system.status"))

    def test_a_wrong_token_closes_the_connection_and_backs_the_address_off(self):
        s = tcp_conn(self.port)
        s.sendall(request("system.hello", {"token": "wrong-token-0000000001"}))
        lines, eof = read_lines(s, count=2, timeout=5)
        s.close()
        self.assertEqual(lines[0]["error"]["data"]["name"], "unauthorized")
        self.assertTrue(eof, "a wrong token closes the connection")
        s = tcp_conn(self.port)
        (reply,), _ = read_lines(s, timeout=5)
        s.close()
        self.assertEqual(reply["error"]["data"]["limit"], "tcp.auth_backoff_ms")
        self.assertLessEqual(reply["error"]["data"]["retry_after_s"], 0.1)
        time.sleep(0.15)
        with psfcam.Client(f"tcp:127.0.0.1:{self.port}", token=TOKEN, timeout=10) as c:
            self.assertIn("state", c.call("system.status"))

    def test_tcp_without_hello_is_closed_after_the_auth_timeout(self):
        wait_until(lambda: status(self.d)["clients"] <= 1, 10, "earlier connections released")
        s = tcp_conn(self.port)
        lines, waited = wait_eof(s, timeout=10)
        s.close()
        self.assertEqual(lines[-1]["error"]["data"]["limit"], "tcp.auth_timeout_s")
        self.assertGreater(waited, 4.5)
        self.assertLess(waited, 7.0)


class SlowSender(unittest.TestCase):
    def test_a_one_byte_at_a_time_sender_is_dropped_after_the_request_timeout(self):
        d = Daemon(overrides={"limits": {"request_timeout_s": 1.0}}).start()
        try:
            s = unix_conn(d)
            line = request("system.status")
            t0 = time.monotonic()
            sent = 0
            try:
                while sent < len(line) and time.monotonic() - t0 < 5:
                    s.send(line[sent:sent + 1])
                    sent += 1
                    time.sleep(0.2)
            except OSError:
                pass  # the daemon hung up
            lines, _ = wait_eof(s, timeout=5)
            s.close()
            self.assertLess(sent, len(line))
            self.assertEqual(lines[-1]["error"]["data"]["limit"], "request_timeout_s")
            self.assertLess(time.monotonic() - t0, 4.0)
            self.assertIn("request took longer", d.read_log())
            # A client that sends its requests whole is not affected.
            with d.client() as c:
                for _ in range(3):
                    c.call("system.status")
                    time.sleep(0.6)
        finally:
            d.cleanup()


class IdleTimeout(unittest.TestCase):
    def test_a_silent_connection_is_closed_after_the_idle_timeout(self):
        d = Daemon(overrides={"limits": {"idle_timeout_s": 1.0}}).start()
        try:
            s = unix_conn(d)
            s.sendall(request("system.status"))
            (reply,), _ = read_lines(s)
            self.assertIn("result", reply)
            lines, waited = wait_eof(s, timeout=5)
            self.assertEqual(lines[-1]["error"]["data"]["limit"], "idle_timeout_s")
            self.assertLess(waited, 3.0)
            s.close()
        finally:
            d.cleanup()


class FailedTokens(unittest.TestCase):
    def test_wrong_tokens_back_off_then_lock_the_address_out(self):
        port = free_port()
        d = Daemon(overrides={"tcp": {"enabled": True, "listen": f"127.0.0.1:{port}", "token": TOKEN,
                                      "auth_backoff_ms": 300, "max_failed_auth": 3, "auth_lockout_s": 600}}).start()
        try:
            def hello(token):
                """(error data or result, whether the daemon closed the connection)."""
                s = tcp_conn(port)
                # A refused connection is told so at once; only an admitted one gets the hello.
                lines, eof = read_lines(s, count=1, timeout=0.2)
                if not lines:
                    s.sendall(request("system.hello", {"token": token}))
                    lines, eof = read_lines(s, count=2, timeout=5)
                s.close()
                return lines[0]["error"]["data"] if "error" in lines[0] else lines[0]["result"], eof

            err, eof = hello("wrong-token-0000000001")
            self.assertEqual(err["name"], "unauthorized")
            self.assertTrue(eof, "a wrong token closes the connection")
            # At once again: refused while the address backs off, with the wait it must sit out.
            err, _ = hello(TOKEN)
            self.assertEqual(err["limit"], "tcp.auth_backoff_ms")
            self.assertGreater(err["retry_after_s"], 0)
            time.sleep(err["retry_after_s"] + 0.1)
            err, _ = hello("wrong-token-0000000002")
            self.assertEqual(err["name"], "unauthorized")
            err, _ = hello(TOKEN)
            self.assertGreater(err["retry_after_s"], 0.3, "the second failure doubles the back-off")
            time.sleep(err["retry_after_s"] + 0.1)
            err, _ = hello("wrong-token-0000000003")
            self.assertEqual(err["name"], "unauthorized")
            # The third failure locks the address out, even for the right token.
            err, _ = hello(TOKEN)
            self.assertEqual(err["limit"], "tcp.max_failed_auth")
            self.assertGreater(err["retry_after_s"], 500)
            self.assertEqual(status(d)["counters"]["auth_failures"], 3)
            # The Unix socket is not affected.
            self.assertIn("state", status(d))
        finally:
            d.cleanup()


class DeviceSettings(DaemonTestCase):
    """device.set checked by the daemon against the device's own limits before the driver sees it."""

    def refusal(self, c, params):
        with self.assertRaises(psfcam.RpcError) as e:
            c.call("device.set", params)
        return e.exception

    def test_an_unknown_device_is_not_found_naming_it(self):
        with self.d.client() as c:
            e = self.refusal(c, {"name": "laser", "settings": {}})
            self.assertEqual((e.name, e.data["field"], e.data["device"]), ("not_found", "params.name", "laser"))

    def test_bad_settings_are_invalid_params_naming_the_field_and_change_nothing(self):
        with self.d.client() as c:
            before = c.call("device.get", {"name": "camera"})
            limits = c.call("device.describe", {"name": "camera"})["limits"]
            for settings, field in (({"shutter": 1}, "shutter"),
                                    ({"gain_db": 1, "width": limits["max_width"] + 1}, "width"),
                                    ({"width": 640.5}, "width"),
                                    ({"exposure_us": 1e300}, "exposure_us"),
                                    ({"trigger": 3}, "trigger")):
                e = self.refusal(c, {"name": "camera", "settings": settings})
                self.assertEqual((e.name, e.data["field"], e.data["device"]),
                                 ("invalid_params", "params.settings." + field, "camera"), settings)
            self.assertEqual(c.call("device.get", {"name": "camera"}), before)
            # The mock actuator once took any inject_fault value as "reconnect".
            e = self.refusal(c, {"name": "focus", "settings": {"inject_fault": 5}})
            self.assertEqual(e.data["field"], "params.settings.inject_fault")
            e = self.refusal(c, {"name": "focus", "settings": {"target_mm": 1e9}})
            self.assertEqual(e.data["field"], "params.settings.target_mm")
            self.assertEqual(c.call("system.status")["state"], "idle")

    def test_device_set_is_refused_while_a_capture_runs(self):
        with self.d.client(timeout=120) as c:
            c.subscribe(["done"])
            started = c.call("capture.start", {"mode": "sweep", "params": {}, "process": False})
            e = self.refusal(c, {"name": "camera", "settings": {"gain_db": 3}})
            self.assertEqual(e.name, "invalid_state")
            self.assertEqual(c.wait_job(started["job"], timeout=120)["state"], "done")
            self.assertEqual(c.call("device.set", {"name": "camera", "settings": {"gain_db": 3}})["gain_db"], 3)
            c.call("device.set", {"name": "camera", "settings": {"gain_db": 0}})


class FileReadsOffTheSocketThreads(unittest.TestCase):
    def test_system_status_answers_while_large_session_reads_are_in_progress(self):
        d = Daemon().start()
        try:
            session = capture_session(d)
            readers, per_reader, chunk = 4, 12, 262144  # frames.tif is longer than one chunk
            conns = [unix_conn(d, timeout=60) for _ in range(readers)]
            for s in conns:  # every read pipelined at once, none of the replies read yet
                s.sendall(b"".join(request("session.read", {"session": session, "file": "frames.tif",
                                                            "offset": 0, "length": chunk}, rid=i)
                                   for i in range(per_reader)))
            answered = 0
            with d.client(timeout=30) as c:
                for _ in range(20):
                    self.assertEqual(c.call("system.status")["state"], "idle")
                    answered += 1
            self.assertEqual(answered, 20)
            # Every read is answered, whole and in the order sent, on each connection.
            for s in conns:
                lines, eof = read_lines(s, count=per_reader, timeout=120)
                self.assertFalse(eof)
                self.assertEqual([l["id"] for l in lines], list(range(per_reader)))
                self.assertTrue(all(len(base64.b64decode(l["result"]["data"])) == chunk for l in lines))
                s.close()
            self.assertIsNone(d.proc.poll())
        finally:
            d.cleanup()


class OthersKeepBeingAnswered(unittest.TestCase):
    def test_status_stays_prompt_while_hostile_clients_run(self):
        port = free_port()
        d = Daemon(overrides={"limits": {"request_timeout_s": 2.0, "max_client_queue_bytes": 8 << 20},
                              "tcp": {"enabled": True, "listen": f"127.0.0.1:{port}", "token": TOKEN}}).start()
        stop = threading.Event()
        threads = []
        try:
            session = capture_session(d)

            def deep_sender():
                while not stop.is_set():
                    try:
                        with unix_conn(d) as s:
                            s.sendall(deep_request(140000))
                            read_lines(s)
                    except OSError:
                        pass

            def never_reader():
                while not stop.is_set():
                    try:
                        with unix_conn(d) as s:
                            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                            s.sendall(request("session.read", {"session": session, "file": "frames.tif"}) * 200)
                            stop.wait(0.5)  # never reads; the daemon drops it at its queue budget
                    except OSError:
                        pass

            def slow_sender():
                while not stop.is_set():
                    try:
                        with unix_conn(d) as s:
                            for b in request("system.status"):
                                if stop.is_set():
                                    break
                                s.send(bytes([b]))
                                time.sleep(0.3)
                    except OSError:
                        pass

            def tcp_squatter():
                while not stop.is_set():
                    conns = []
                    try:
                        for _ in range(16):
                            conns.append(tcp_conn(port))
                        stop.wait(1.0)
                    except OSError:
                        pass
                    for s in conns:
                        s.close()

            for fn in (deep_sender, never_reader, slow_sender, tcp_squatter):
                threads.append(threading.Thread(target=fn, daemon=True))
                threads[-1].start()
            time.sleep(0.5)
            latencies = []
            with d.client(timeout=10) as c:
                for _ in range(200):
                    t0 = time.monotonic()
                    c.call("system.status")
                    latencies.append(time.monotonic() - t0)
                    time.sleep(0.01)
            latencies.sort()
            p50, p99, worst = (latencies[len(latencies) // 2], latencies[int(len(latencies) * 0.99) - 1], latencies[-1])
            print(f"\nsystem.status under 4 hostile clients: 200 calls, p50 {p50 * 1000:.1f} ms, "
                  f"p99 {p99 * 1000:.1f} ms, max {worst * 1000:.1f} ms")
            # The goal is 50 ms at p99; on a loaded shared machine only "answered promptly" is asserted.
            self.assertLess(worst, 1.0)
            self.assertIsNone(d.proc.poll())
        finally:
            stop.set()
            for t in threads:
                t.join(10)
            d.cleanup()


if __name__ == "__main__":
    unittest.main()
