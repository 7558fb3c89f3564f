"""The Makefile's first run on a fresh machine: ccache installed by `deps` is used by the very first
configure, `make demo` builds only psfcamd and psfcam, and `make test` / `make demo` print their time.

The Makefile is run from a copy in a temporary folder whose PATH holds only stand-ins: `cmake` and
`ctest` record how they were called, and scripts/install-deps.sh "installs" ccache (it creates it
on PATH), as on a machine where ccache is missing until install-deps has run.
"""

import os
import re
import shutil
import subprocess
import tempfile
import unittest

from daemon_fixture import SOURCE

RECORDER = """#!/bin/sh
echo "${0##*/} PSFCAM_CCACHE=$PSFCAM_CCACHE $*" >> "$LOG"
"""

INSTALL_DEPS = """#!/bin/sh
printf '#!/bin/sh\\nexec "$@"\\n' > "$BIN/ccache"
/bin/chmod +x "$BIN/ccache"
"""


@unittest.skipUnless(shutil.which("make"), "make not installed")
class FirstRun(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.mkdtemp(prefix="psfcam-firstrun-")
        self.bin = os.path.join(self.dir, "bin")
        self.log = os.path.join(self.dir, "calls.log")
        os.makedirs(self.bin)
        os.makedirs(os.path.join(self.dir, "scripts"))
        shutil.copy(os.path.join(SOURCE, "Makefile"), self.dir)
        self.write("scripts/install-deps.sh", INSTALL_DEPS)
        self.write("scripts/demo.sh", RECORDER)
        self.write("bin/cmake", RECORDER)
        self.write("bin/ctest", RECORDER)
        self.make = shutil.which("make")

    def tearDown(self):
        shutil.rmtree(self.dir, ignore_errors=True)

    def write(self, rel, text):
        path = os.path.join(self.dir, rel)
        with open(path, "w") as f:
            f.write(text)
        os.chmod(path, 0o755)

    def run_make(self, target):
        # Only the stand-ins are on PATH: the machine's own ccache must not be found.
        env = {"PATH": self.bin, "LOG": self.log, "BIN": self.bin, "HOME": self.dir}
        r = subprocess.run([self.make, "-C", self.dir, "JOBS=1", target], env=env, capture_output=True,
                           text=True, timeout=60)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        with open(self.log) as f:
            return r.stdout, f.read().splitlines()

    def test_first_configure_uses_the_ccache_that_deps_installed(self):
        self.assertFalse(os.path.exists(os.path.join(self.bin, "ccache")))
        _, calls = self.run_make("build")
        configure = [c for c in calls if c.startswith("cmake ") and "--preset default" in c and "--build" not in c]
        self.assertEqual(len(configure), 1, calls)
        self.assertIn("PSFCAM_CCACHE=" + os.path.join(self.bin, "ccache") + " ", configure[0])

    def test_demo_builds_only_what_it_runs(self):
        out, calls = self.run_make("demo")
        builds = [c for c in calls if c.startswith("cmake ") and "--build" in c]
        self.assertEqual(len(builds), 1, calls)
        self.assertTrue(builds[0].endswith("--target psfcamd psfcam"), builds[0])
        self.assertTrue(any(c.startswith("demo.sh ") for c in calls), calls)
        self.assertRegex(out, r"make demo: \d+ min \d+ s \(exit 0\)")

    def test_test_builds_everything_runs_ctest_and_prints_its_time(self):
        out, calls = self.run_make("test")
        builds = [c for c in calls if c.startswith("cmake ") and "--build" in c]
        self.assertEqual(len(builds), 1, calls)
        self.assertNotIn("--target", builds[0])
        self.assertTrue(any(re.match(r"ctest .*--preset default", c) for c in calls), calls)
        self.assertRegex(out, r"make test: \d+ min \d+ s \(exit 0\)")

    def test_a_failing_test_run_keeps_its_exit_code(self):
        self.write("bin/ctest", "#!/bin/sh\nexit 8\n")
        env = {"PATH": self.bin, "LOG": self.log, "BIN": self.bin, "HOME": self.dir}
        r = subprocess.run([self.make, "-C", self.dir, "JOBS=1", "test"], env=env, capture_output=True, text=True,
                           timeout=60)
        self.assertNotEqual(r.returncode, 0)
        self.assertRegex(r.stdout, r"make test: \d+ min \d+ s \(exit 2\)")


if __name__ == "__main__":
    unittest.main()
