"""systemd-analyze verify accepts the shipped units (with ExecStart pointed at the built daemon)."""

import os
import shutil
import subprocess
import tempfile
import unittest

from daemon_fixture import PSFCAMD, SOURCE


@unittest.skipUnless(shutil.which("systemd-analyze"), "systemd-analyze not installed")
class SystemdUnits(unittest.TestCase):
    def test_units_verify(self):
        tmp = tempfile.mkdtemp(prefix="psfcam-units-")
        try:
            for unit in ("psfcamd.service", "psfcamd.socket"):
                text = open(os.path.join(SOURCE, "systemd", unit)).read()
                text = text.replace("/usr/bin/psfcamd", os.path.abspath(PSFCAMD))
                with open(os.path.join(tmp, unit), "w") as f:
                    f.write(text)
            r = subprocess.run(["systemd-analyze", "verify", "--man=no",
                                os.path.join(tmp, "psfcamd.service"), os.path.join(tmp, "psfcamd.socket")],
                               capture_output=True, text=True, timeout=60, cwd=tmp)
            # Lines about this sandbox (no running systemd, no psfcam user) are not unit errors.
            problems = [l for l in (r.stdout + r.stderr).splitlines()
                        if l.strip() and "psfcam" in l and "Failed to" not in l[:0]
                        and not any(s in l for s in ("user", "User", "group", "Group"))]
            self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
            self.assertEqual(problems, [], "\n".join(problems))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def test_service_has_the_required_settings(self):
        text = open(os.path.join(SOURCE, "systemd", "psfcamd.service")).read()
        for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=psfcam", "RuntimeDirectory=",
                    "StateDirectory=", "NoNewPrivileges=yes", "ProtectSystem=strict", "ProtectHome=yes",
                    "PrivateTmp=yes", "DeviceAllow="):
            self.assertIn(key, text)


if __name__ == "__main__":
    unittest.main()
