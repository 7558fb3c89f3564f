"""psfcamd's resident memory across back-to-back processed sweeps: what a capture and its pipeline
run allocate goes back to the kernel when the job ends, and nothing grows from capture to capture.

A 640x512 simulated sweep of 12 frames (each float frame 1.3 MB, so image buffers go through the
daemon's pool as at full size), processed; RSS is read from /proc after each capture's job is done.
"""
import os
import unittest

from daemon_fixture import Daemon, small_rig

FRAMES = 12
CAPTURES = 5


def status_kb(pid, field):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise AssertionError(f"no {field} for pid {pid}")


def sweep_params(c, frames):
    """Sweep params whose plan has `frames` frames on this rig (the near limit is searched)."""
    lo, hi = 0.12, 5.0  # metres: nearer gives more frames
    for _ in range(40):
        z = (lo * hi) ** 0.5
        n = c.call("capture.plan", {"mode": "sweep", "params": {"z_min_m": z}})["frame_count"]
        if n == frames:
            return {"z_min_m": z}
        lo, hi = (z, hi) if n > frames else (lo, z)
    raise AssertionError(f"no near limit gives a {frames}-frame sweep")


class MemoryTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.d = Daemon(rig=small_rig("sim-voicecoil", 640, 512), overrides={"log_level": "warn"}).start()
        pid = cls.d.proc.pid
        cls.idle_kb = status_kb(pid, "VmRSS")
        cls.after_kb = []
        with cls.d.client(timeout=120) as c:
            params = sweep_params(c, FRAMES)
            for _ in range(CAPTURES):
                final = c.capture("sweep", params, process=True)
                assert final["state"] == "done", final
                cls.after_kb.append(status_kb(pid, "VmRSS"))
                c.call("session.delete", {"session": final["session"]})
        cls.peak_kb = status_kb(pid, "VmHWM")
        print("RSS after each capture (MB):", [kb // 1024 for kb in cls.after_kb], "idle", cls.idle_kb // 1024, "peak", cls.peak_kb // 1024)

    @classmethod
    def tearDownClass(cls):
        cls.d.cleanup()

    def test_a_processed_capture_returns_its_working_memory_when_it_ends(self):
        # The peak (VmHWM) holds the live frames (12 x 1.3 MB float), the pipeline's maps and the
        # simulator's render caches; after the job only the caches stay (for this rig about a
        # fifth of the rise). With freed buffers kept for reuse the RSS stays near the peak.
        rise = self.peak_kb - self.idle_kb
        self.assertGreater(rise, 30 * 1024, "the sweeps should need tens of MB")
        for i, kb in enumerate(self.after_kb, 1):
            self.assertLess(kb - self.idle_kb, rise / 2,
                            f"after capture {i}: RSS {kb // 1024} MB, idle {self.idle_kb // 1024} MB, "
                            f"peak {self.peak_kb // 1024} MB")

    def test_resident_memory_does_not_grow_from_capture_to_capture(self):
        # Capture 2 on is the same work as capture 2 (the render caches are filled by capture 1);
        # 4 MB is two huge pages of slack for heap and thread-stack pages that come and go.
        second, last = self.after_kb[1], self.after_kb[-1]
        self.assertLessEqual(last - second, 4 * 1024,
                             f"RSS after capture 2: {second // 1024} MB, after {CAPTURES}: {last // 1024} MB "
                             f"(all: {[kb // 1024 for kb in self.after_kb]})")


if __name__ == "__main__":
    unittest.main()
