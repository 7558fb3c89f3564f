"""Measured FFT plans persist between processes: `psfcam process coded-pair` writes FFTW wisdom to
the user's cache folder by default ($XDG_CACHE_HOME/psfcam/fftw-wisdom, else ~/.cache/psfcam), to
the file PSFCAM_FFTW_WISDOM names, and nowhere when that variable is set and empty. A second run
with the same wisdom gives the same outputs, byte for byte."""

import os
import stat
import subprocess
import tempfile
import unittest

from daemon_fixture import PSFCAM

SMALL = ["--set", "width=96", "--set", "height=80"]


def run(env, *args):
    r = subprocess.run([PSFCAM, "--quiet", *args], capture_output=True, text=True, timeout=300, env=env)
    if r.returncode != 0:
        raise AssertionError(f"psfcam {' '.join(args)} failed ({r.returncode}): {r.stderr}")
    return r


class FftwWisdomTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = self.tmp.name
        self.session = os.path.join(self.dir, "pair")
        base = {k: v for k, v in os.environ.items() if k not in ("PSFCAM_FFTW_WISDOM", "XDG_CACHE_HOME")}
        self.base = base
        run(dict(base, HOME=self.dir), "simulate", "plane", "--mode", "coded_pair", "--out", self.session, *SMALL)

    def tearDown(self):
        self.tmp.cleanup()

    def process(self, env, out):
        run(env, "process", "coded-pair", "-i", self.session, "-o", os.path.join(self.dir, out), "--blur-range", "0:6")
        with open(os.path.join(self.dir, out, "blur.tif"), "rb") as f:
            return f.read()

    def test_default_is_the_users_cache_folder(self):
        home = os.path.join(self.dir, "home")
        os.makedirs(home)
        env = dict(self.base, HOME=home)
        first = self.process(env, "o1")
        wisdom = os.path.join(home, ".cache", "psfcam", "fftw-wisdom")
        self.assertTrue(os.path.isfile(wisdom), os.listdir(home))
        self.assertGreater(os.path.getsize(wisdom), 0)
        self.assertEqual(stat.S_IMODE(os.stat(os.path.dirname(wisdom)).st_mode), 0o700)
        with open(wisdom) as f:
            self.assertIn("fftw", f.read(200))
        # the second run plans from the file: the same plans, the same bytes
        self.assertEqual(self.process(env, "o2"), first)
        # XDG_CACHE_HOME wins over HOME
        xdg = os.path.join(self.dir, "xdg")
        self.process(dict(env, XDG_CACHE_HOME=xdg), "o3")
        self.assertTrue(os.path.isfile(os.path.join(xdg, "psfcam", "fftw-wisdom")))

    def test_the_variable_names_the_file_or_turns_it_off(self):
        home = os.path.join(self.dir, "home2")
        os.makedirs(home)
        named = os.path.join(self.dir, "named-wisdom")
        self.process(dict(self.base, HOME=home, PSFCAM_FFTW_WISDOM=named), "o4")
        self.assertTrue(os.path.isfile(named))
        self.assertFalse(os.path.exists(os.path.join(home, ".cache")))
        self.process(dict(self.base, HOME=home, PSFCAM_FFTW_WISDOM=""), "o5")
        self.assertFalse(os.path.exists(os.path.join(home, ".cache")))


if __name__ == "__main__":
    unittest.main()
