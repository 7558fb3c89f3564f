"""psfcamd under concurrent load: many clients asking at once, subscribers, a capture, and a cancel
and an abort racing each other. Run in the default build and, in CI, against the ThreadSanitizer
build's psfcamd (the `tsan` preset), where any data race stops the daemon."""

import os
import threading
import time
import unittest

import psfcam
from daemon_fixture import Daemon, tiffinfo_messages, wait_for_frames, wait_until

CLIENTS = 8  # request loops at once, beside the capture's own client
ROUNDS = 12  # each client's passes over READS (bounded: no loop waits on the daemon's timing)
READS = [
    ("system.status", {}),
    ("job.list", {}),
    ("device.list", {}),
    ("device.get", {"name": "camera"}),
    ("session.list", {"limit": 5}),
]
# Device commands a client may send while the capture runs: they either run (no capture yet, or
# already over) or are refused with invalid_state, never interleaved with the capture.
COMMANDS = [
    ("aperture.select", {"slot": 0}),
    ("device.set", {"name": "camera", "settings": {"gain_db": 0}}),
]
SWEEP = {"mode": "sweep", "params": {"z_min_m": 0.4, "frame_rate_hz": 30}, "process": False}


class Worker(threading.Thread):
    """One client: every other one subscribed to state and done events, then ROUNDS passes over
    READS and COMMANDS. Counts the replies, keeps the events and every unexpected failure."""

    def __init__(self, daemon, index, start_line):
        super().__init__(daemon=True)
        self.d, self.index, self.start_line = daemon, index, start_line
        self.replies, self.refused, self.failures, self.events = 0, 0, [], []

    def run(self):
        try:
            with self.d.client(timeout=60) as c:
                if self.index % 2 == 0:
                    c.subscribe(["state", "done"])
                self.start_line.wait(timeout=30)
                for _ in range(ROUNDS):
                    for method, params in READS:
                        c.call(method, params)
                        self.replies += 1
                    for method, params in COMMANDS:
                        try:
                            c.call(method, params)
                        except psfcam.RpcError as e:
                            if e.name != "invalid_state":
                                raise
                            self.refused += 1
                        self.replies += 1
                # A subscriber stays until it hears the capture end (bounded).
                deadline = time.monotonic() + (120 if self.index % 2 == 0 else 0)
                while time.monotonic() < deadline and not any(e["method"] == "event.done" for e in self.events):
                    ev = c.next_event(0.5)
                    if ev:
                        self.events.append(ev)
        except Exception as e:  # a lost connection, a timeout, an unexpected error code
            self.failures.append(f"client {self.index}: {type(e).__name__}: {e}")


class ConcurrentClients(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.d = Daemon().start(timeout=60)
        with cls.d.client() as c:  # a pattern in the slot the loops select
            c.call("aperture.upload", {"slot": 0, "pattern": "circular"})

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def race_cancel_and_abort(self, job):
        """job.cancel and capture.abort sent at the same moment from two connections."""
        gate = threading.Barrier(2, timeout=30)
        answers, errors = {}, []

        def send(method, params):
            try:
                with self.d.client() as c:
                    gate.wait()
                    answers[method] = c.call(method, params)
            except Exception as e:
                errors.append(f"{method}: {type(e).__name__}: {e}")

        threads = [threading.Thread(target=send, args=("job.cancel", {"job": job})),
                   threading.Thread(target=send, args=("capture.abort", {}))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        self.assertEqual(errors, [])
        return answers

    def test_many_clients_a_capture_and_a_racing_cancel_keep_every_reply_and_a_consistent_session(self):
        start_line = threading.Event()
        workers = [Worker(self.d, i, start_line) for i in range(CLIENTS)]
        for w in workers:
            w.start()
        with self.d.client(timeout=60) as c:
            c.subscribe()
            started = c.call("capture.start", SWEEP)
            job = started["job"]
            start_line.set()  # the request loops run while the capture does
            wait_for_frames(c, 2, timeout=120)
            # Mid-capture the capture owns the devices: a client's LCoS command is refused.
            for method, params in COMMANDS:
                with self.assertRaises(psfcam.RpcError, msg=method) as e:
                    c.call(method, params)
                self.assertEqual(e.exception.name, "invalid_state", method)
            answers = self.race_cancel_and_abort(job)
            final = c.wait_job(job, timeout=120)
            for w in workers:
                w.join(timeout=300)
            self.assertFalse(any(w.is_alive() for w in workers), "a client loop did not finish")
            self.assertIsNone(self.d.proc.poll(), "psfcamd exited: " + self.d.read_log())

            # Every client got a reply to every request; only invalid_state refusals were errors.
            self.assertEqual([f for w in workers for f in w.failures], [])
            per_client = ROUNDS * (len(READS) + len(COMMANDS))
            self.assertEqual([w.replies for w in workers], [per_client] * CLIENTS)

            # The cancel and the abort both reached the one running capture, which ends cancelled
            # (or done, when it finished before either arrived).
            self.assertIn(final["state"], ("cancelled", "done"), final)
            if final["state"] == "cancelled":
                self.assertTrue(answers["job.cancel"]["cancelled"] or answers["capture.abort"]["aborted"], answers)
            st = self.d.wait_state(c, ["idle"], timeout=60)
            self.assertEqual(st["jobs"], [])

            # The session on disk agrees with itself: every frame meta.json lists is a page of
            # frames.tif, and every scheduled slot is saved or counted missing.
            self.assertIsNotNone(final["session"], final)
            meta = c.call("session.describe", {"session": final["session"]})["meta"]
            # A cancelled capture keeps what it saved (incomplete), or fails when it saved nothing.
            expected = "complete" if final["state"] == "done" else "incomplete" if meta["frames"] else "failed"
            self.assertEqual(meta["status"], expected, meta)
            path = os.path.join(self.d.data, "sessions", final["session"], "frames.tif")
            if meta["frames"]:
                pages, _ = tiffinfo_messages(path)
                self.assertEqual(pages, len(meta["frames"]))
            self.assertLessEqual(len(meta["frames"]), meta["plan"]["frame_count"])

            # Subscribers among the loops saw the capture end with the state job.status gives.
            for w in workers[::2]:
                done = [e["params"] for e in w.events if e["method"] == "event.done" and e["params"]["job"] == job]
                self.assertEqual([e["state"] for e in done], [final["state"]], f"client {w.index}")

            # The connection count follows the clients that left (the loops and the racers).
            wait_until(lambda: c.call("system.status")["clients"] == 1, 20, "system.status clients == 1")

            # The daemon goes on: a second capture runs to the end.
            again = c.call("capture.start", dict(SWEEP, params={"z_min_m": 0.4}))
            self.assertEqual(c.wait_job(again["job"], timeout=300)["state"], "done")


if __name__ == "__main__":
    unittest.main()
