"""psfcam: a stdlib-only Python client for psfcamd (JSON-RPC 2.0, one JSON object per line).

    import psfcam
    with psfcam.Client("/run/psfcamd/psfcamd.sock") as cam:
        print(cam.call("system.status")["state"])
        job = cam.call("capture.start", {"mode": "sweep", "params": {"z_min_m": 0.4}})["job"]
        final = cam.wait_job(job, on_event=print)

Notifications that arrive while a call waits for its reply are queued and returned by
next_event() / wait_job(), so one connection can both subscribe and call.
"""

from __future__ import annotations

import base64
import collections
import json
import os
import select
import socket
import time
from typing import Any, Callable, Deque, Dict, Iterator, Optional

__all__ = ["Client", "RpcError", "ConnectionError_", "DEFAULT_SOCKET"]

DEFAULT_SOCKET = os.environ.get("PSFCAM_SOCKET", "/run/psfcamd/psfcamd.sock")


class RpcError(Exception):
    """An error reply: .code (int), .name, .message, .data (dict, e.g. data['field'])."""

    def __init__(self, code: int, message: str, data: Optional[dict] = None):
        super().__init__(f"{code} {message}")
        self.code = code
        self.message = message
        self.data = data or {}
        self.name = self.data.get("name", "")


class ConnectionError_(Exception):
    """The daemon could not be reached, or the connection broke or timed out."""


class Client:
    """A connection to psfcamd over a Unix socket path or "tcp:HOST:PORT"."""

    def __init__(self, address: str = DEFAULT_SOCKET, timeout: float = 60.0, token: Optional[str] = None,
                 name: str = "psfcam.py"):
        self.timeout = timeout
        self._buf = b""
        self._events: Deque[dict] = collections.deque()
        self._next_id = 1
        try:
            if address.startswith("tcp:"):
                host, _, port = address[4:].rpartition(":")
                self._sock = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout)
            else:
                path = address[5:] if address.startswith("unix:") else address
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                self._sock.settimeout(timeout)
                self._sock.connect(path)
        except OSError as e:
            raise ConnectionError_(f"cannot connect to {address}: {e}") from e
        if token is not None or address.startswith("tcp:"):
            self.hello = self.call("system.hello", {"client": name, "token": token or ""})

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- wire ---------------------------------------------------------------------------------
    def _send(self, obj: dict) -> None:
        try:
            self._sock.sendall((json.dumps(obj) + "\n").encode())
        except OSError as e:
            raise ConnectionError_(f"send failed: {e}") from e

    def _read_line(self, timeout: float) -> Optional[bytes]:
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self._sock], [], [], left)
            if not ready:
                return None
            try:
                chunk = self._sock.recv(65536)
            except OSError as e:
                raise ConnectionError_(f"recv failed: {e}") from e
            if not chunk:
                raise ConnectionError_("the daemon closed the connection")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line

    def call(self, method: str, params: Optional[dict] = None, timeout: Optional[float] = None) -> Any:
        """Calls a method and returns its result; raises RpcError for an error reply."""
        rid = self._next_id
        self._next_id += 1
        self._send({"jsonrpc": "2.0", "id": rid, "method": method, "params": params or {}})
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            line = self._read_line(max(0.0, deadline - time.monotonic()))
            if line is None:
                raise ConnectionError_(f"{method}: no reply within {timeout or self.timeout} s")
            msg = json.loads(line)
            if "id" not in msg:
                self._events.append(msg)
                continue
            if msg["id"] is None and "error" in msg:
                # The daemon could not read this request's id (a line over the size limit, or not
                # JSON): with one call in flight, the error is this call's.
                e = msg["error"]
                raise RpcError(e.get("code", -32603), e.get("message", ""), e.get("data"))
            if msg["id"] != rid:
                continue
            if "error" in msg:
                e = msg["error"]
                raise RpcError(e.get("code", -32603), e.get("message", ""), e.get("data"))
            return msg.get("result")

    # -- events -------------------------------------------------------------------------------
    def subscribe(self, events: Optional[list] = None) -> list:
        return self.call("events.subscribe", {"events": events} if events else {})["subscribed"]

    def next_event(self, timeout: float = 1.0) -> Optional[dict]:
        """The next notification ({'method': 'event.<kind>', 'params': {...}}) or None."""
        if self._events:
            return self._events.popleft()
        line = self._read_line(timeout)
        if line is None:
            return None
        msg = json.loads(line)
        return msg if "id" not in msg else None

    def events(self, timeout: float = 1.0) -> Iterator[dict]:
        while True:
            ev = self.next_event(timeout)
            if ev is None:
                return
            yield ev

    def wait_job(self, job: str, timeout: float = 600.0,
                 on_event: Optional[Callable[[dict], None]] = None) -> dict:
        """Waits for a job to end (subscribe first to get its events) and returns job.status."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ev = self.next_event(min(0.5, max(0.0, deadline - time.monotonic())))
            if ev is not None:
                if ev.get("params", {}).get("job") != job:
                    continue
                if on_event:
                    on_event(ev)
                if ev.get("method") == "event.done":
                    break
            else:
                st = self.call("job.status", {"job": job})
                if st["state"] not in ("queued", "running"):
                    return st
        else:
            raise ConnectionError_(f"job {job} did not finish within {timeout} s")
        return self.call("job.status", {"job": job})

    # -- conveniences -------------------------------------------------------------------------
    def capture(self, mode: str, params: Optional[dict] = None, wait: bool = True, **kw: Any) -> dict:
        """Starts a capture; with wait=True returns the final job status."""
        if wait:
            self.subscribe(["progress", "warning", "done"])
        req: Dict[str, Any] = {"mode": mode, "params": params or {}}
        req.update(kw)
        started = self.call("capture.start", req)
        return self.wait_job(started["job"]) if wait else started

    def download(self, session: str, file: str, dest: str, chunk: int = 262144) -> int:
        """Copies a session file to `dest` through session.read; returns the byte count."""
        offset = 0
        tmp = dest + ".part"
        with open(tmp, "wb") as out:
            while True:
                r = self.call("session.read", {"session": session, "file": file, "offset": offset, "length": chunk})
                data = base64.b64decode(r["data"])
                out.write(data)
                offset += len(data)
                if r["eof"] or not data:
                    break
        os.replace(tmp, dest)
        return offset
