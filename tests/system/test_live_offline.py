"""A sweep processed live by psfcamd (each frame pushed into the in-focus sums as it arrives) and the
same session processed offline by `psfcam process sweep` give the same outputs, byte for byte: the
batch in-focus stage sums the frames in the live path's order and stripes, and the offline run
scales the frames by the bit depth the capture recorded in meta.json."""

import glob
import json
import os
import shutil
import subprocess
import tempfile
import unittest

from daemon_fixture import PSFCAM, DaemonTestCase

OUTPUTS = ("allfocus.tif", "index.tif", "confidence.tif")


def read_bytes(path):
    with open(path, "rb") as f:
        return f.read()


class LiveAndOffline(DaemonTestCase):
    def capture_processed(self):
        with self.d.client(timeout=120) as c:
            final = c.capture("sweep", {"z_min_m": 0.4}, process=True)
        self.assertEqual(final["state"], "done", final)
        dirs = glob.glob(os.path.join(self.d.data, "**", final["session"]), recursive=True)
        self.assertEqual(len(dirs), 1, dirs)
        # The wait after the sweep holds the whole pipeline run (and the session's finishing).
        pipeline = final["result"]["pipeline"]
        self.assertGreaterEqual(pipeline["after_last_frame_ms"], pipeline["total_ms"])
        return dirs[0]

    def test_an_offline_run_of_a_live_processed_sweep_gives_the_same_files(self):
        session = self.capture_processed()
        with open(os.path.join(session, "meta.json")) as f:
            meta = json.load(f)
        self.assertEqual(meta["bit_depth"], 12)  # the mock camera's, recorded for the offline run
        with open(os.path.join(session, "report.json")) as f:
            live = json.load(f)
        self.assertEqual(live["input"]["source"], "frames streamed during the capture")
        out = tempfile.mkdtemp(prefix="psfcam-offline-")
        try:
            r = subprocess.run([PSFCAM, "--quiet", "process", "sweep", "-i", session, "-o", out],
                               capture_output=True, text=True, timeout=300)
            self.assertEqual(r.returncode, 0, r.stderr)
            with open(os.path.join(out, "report.json")) as f:
                offline = json.load(f)
            self.assertEqual(offline["input"]["source"], session)
            for name in OUTPUTS:
                self.assertEqual(read_bytes(os.path.join(session, name)), read_bytes(os.path.join(out, name)),
                                 f"{name}: live and offline differ")
            self.assertEqual(live["model_order"], offline["model_order"])
        finally:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    unittest.main()
