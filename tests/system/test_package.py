"""The Debian package (`make package`, CPack DEB): built from this build's psfcamd and psfcam into a
temporary folder, unpacked into a throw-away root and checked there: files, owners and modes, the
conffile, the rewritten config (its daemon runs from the unpacked tree and serves the packaged
reference charts), the charts against docs/results, the postinst (the user it creates, nothing
enabled), and lintian without errors."""

import glob
import json
import os
import re
import shutil
import socket
import subprocess
import tempfile
import unittest
import urllib.request

import psfcam
from daemon_fixture import BUILD, SOURCE, wait_until

EXPECTED = {  # path in the package → mode
    "./usr/bin/psfcamd": "-rwxr-xr-x",
    "./usr/bin/psfcam": "-rwxr-xr-x",
    "./etc/psfcamd/psfcamd.json": "-rw-r--r--",
    "./lib/systemd/system/psfcamd.service": "-rw-r--r--",
    "./lib/systemd/system/psfcamd.socket": "-rw-r--r--",
    "./usr/lib/sysusers.d/psfcam.conf": "-rw-r--r--",
    "./usr/lib/tmpfiles.d/psfcam.conf": "-rw-r--r--",
    "./usr/share/psfcam/udev/60-psfcam.rules": "-rw-r--r--",
    "./usr/share/psfcam/rigs/sim-voicecoil.json": "-rw-r--r--",
    "./usr/share/psfcam/rigs/hw-usb-voicecoil.json": "-rw-r--r--",
    "./usr/share/psfcam/apertures/index.json": "-rw-r--r--",
    "./usr/share/psfcam/apertures/pair-A.png": "-rw-r--r--",
    "./usr/share/psfcam/charts/index.json": "-rw-r--r--",
    "./usr/share/psfcam/charts/frontier-sweep.png": "-rw-r--r--",
    "./usr/share/psfcam/charts/breakdown-sweep.png": "-rw-r--r--",
    "./usr/share/psfcam/charts/calibration.png": "-rw-r--r--",
    "./usr/share/doc/psfcam/copyright": "-rw-r--r--",
    "./usr/share/doc/psfcam/changelog.gz": "-rw-r--r--",
}

STUB = '#!/bin/sh\necho "${0##*/} $*" >> "$CALLS"\n'


@unittest.skipUnless(shutil.which("cpack") and shutil.which("dpkg-deb"), "cpack or dpkg-deb not installed")
class DebianPackage(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.dir = tempfile.mkdtemp(prefix="psfcam-pkg-")
        r = subprocess.run(["cpack", "-G", "DEB", "-B", cls.dir], cwd=BUILD, capture_output=True, text=True,
                           timeout=300)
        if r.returncode != 0:
            raise AssertionError("cpack failed: " + r.stdout + r.stderr)
        debs = glob.glob(os.path.join(cls.dir, "*.deb"))
        assert len(debs) == 1, debs
        cls.deb = debs[0]
        cls.root = os.path.join(cls.dir, "root")
        subprocess.run(["dpkg-deb", "-x", cls.deb, cls.root], check=True, timeout=60)
        cls.control = os.path.join(cls.dir, "control")
        subprocess.run(["dpkg-deb", "-e", cls.deb, cls.control], check=True, timeout=60)

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.dir, ignore_errors=True)

    def field(self, name):
        return subprocess.run(["dpkg-deb", "-f", self.deb, name], capture_output=True, text=True,
                              check=True).stdout.strip()

    def test_name_version_and_dependencies(self):
        arch = subprocess.run(["dpkg", "--print-architecture"], capture_output=True, text=True).stdout.strip()
        self.assertRegex(os.path.basename(self.deb), r"^psfcam_\d+\.\d+\.\d+_" + arch + r"\.deb$")
        self.assertEqual(self.field("Package"), "psfcam")
        depends = self.field("Depends")
        for lib in ("systemd", "libopencv-core", "libfftw3", "libtiff"):
            self.assertIn(lib, depends)

    def test_files_owners_and_modes(self):
        listing = subprocess.run(["dpkg-deb", "-c", self.deb], capture_output=True, text=True, check=True).stdout
        entries = {}
        for line in listing.splitlines():
            mode, owner, _, _, _, path = line.split(None, 5)
            entries[path.split(" -> ")[0]] = (mode, owner)
        for path, mode in EXPECTED.items():
            self.assertIn(path, entries)
            self.assertEqual(entries[path][0], mode, path)
        self.assertEqual({owner for _, owner in entries.values()}, {"root/root"})
        # The udev rules are not active on install: nothing under a udev rules folder.
        self.assertEqual([p for p in entries if "/udev/rules.d" in p], [])

    def test_the_binaries_are_stripped(self):
        sections = subprocess.run(["readelf", "-S", os.path.join(self.root, "usr/bin/psfcamd")], capture_output=True,
                                  text=True, check=True).stdout
        self.assertNotIn(".debug_info", sections)

    def test_the_config_is_a_conffile_pointing_into_usr_share(self):
        with open(os.path.join(self.control, "conffiles")) as f:
            self.assertEqual(f.read().split(), ["/etc/psfcamd/psfcamd.json"])
        with open(os.path.join(self.root, "etc/psfcamd/psfcamd.json")) as f:
            cfg = json.load(f)
        self.assertEqual(cfg["rig"], "/usr/share/psfcam/rigs/sim-voicecoil.json")
        self.assertEqual(cfg["aperture_bank"], "/usr/share/psfcam/apertures")
        self.assertEqual(cfg["socket"], "/run/psfcamd/psfcamd.sock")
        self.assertTrue(os.path.isfile(self.root + cfg["rig"]))
        self.assertTrue(os.path.isfile(os.path.join(self.root + cfg["aperture_bank"], "index.json")))

    def test_the_reference_charts_are_those_of_docs_results(self):
        charts = os.path.join(self.root, "usr/share/psfcam/charts")
        with open(os.path.join(SOURCE, "docs", "results", "charts.json")) as f:
            index = json.load(f)
        self.assertEqual(sorted(os.listdir(charts)), sorted(["index.json"] + [c["name"] + ".png" for c in index["charts"]]))
        with open(os.path.join(charts, "index.json")) as f:
            self.assertEqual(json.load(f), index)
        for c in index["charts"]:
            with open(os.path.join(charts, c["name"] + ".png"), "rb") as a, \
                    open(os.path.join(SOURCE, "docs", "results", c["source"]), "rb") as b:
                self.assertEqual(a.read(), b.read(), c["name"])

    def test_the_unpacked_daemon_runs_on_the_packaged_config(self):
        with open(os.path.join(self.root, "etc/psfcamd/psfcamd.json")) as f:
            text = f.read().replace('"/usr/share/psfcam/', '"' + self.root + "/usr/share/psfcam/")
        cfg = json.loads(text)
        work = os.path.join(self.dir, "run")
        os.makedirs(work)
        cfg.update({"socket": os.path.join(work, "psfcamd.sock"), "data_dir": os.path.join(work, "data")})
        # The viewer on, with no charts_dir: the daemon finds the packaged charts beside itself
        # (<root>/usr/bin/../share/psfcam/charts), as an installed one finds /usr/share/psfcam/charts.
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cfg["http"] = {"enabled": True, "listen": f"127.0.0.1:{port}"}
        with open(os.path.join(work, "psfcamd.json"), "w") as f:
            json.dump(cfg, f)
        log = open(os.path.join(work, "log"), "wb")
        proc = subprocess.Popen([os.path.join(self.root, "usr/bin/psfcamd"), "--config", os.path.join(work, "psfcamd.json")],
                                stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: os.path.exists(cfg["socket"]) or proc.poll() is not None, 30, "the packaged psfcamd")
            with psfcam.Client(cfg["socket"], timeout=30) as c:
                status = c.call("system.status")
            self.assertEqual(status["state"], "idle", status)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/charts", timeout=10) as r:
                listing = json.load(r)
            self.assertTrue(listing["dir_found"])
            self.assertIn("frontier-sweep", [c["name"] for c in listing["charts"]])
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/charts/frontier-sweep.png", timeout=10) as r:
                self.assertEqual(r.headers["Content-Type"], "image/png")
                self.assertEqual(r.read()[:8], b"\x89PNG\r\n\x1a\n")
        finally:
            proc.terminate()
            proc.wait(timeout=30)
            log.close()

    def run_postinst(self, root):
        stubs = os.path.join(self.dir, "stubs")
        os.makedirs(stubs, exist_ok=True)
        for name in ("systemd-tmpfiles", "systemctl", "deb-systemd-invoke", "deb-systemd-helper", "udevadm",
                     "usermod", "useradd", "adduser", "gpasswd"):
            with open(os.path.join(stubs, name), "w") as f:
                f.write(STUB)
            os.chmod(os.path.join(stubs, name), 0o755)
        calls = os.path.join(self.dir, "calls")
        env = {"PATH": stubs + ":/usr/sbin:/usr/bin:/sbin:/bin", "CALLS": calls, "DPKG_ROOT": root}
        r = subprocess.run([os.path.join(self.control, "postinst"), "configure", ""], env=env, capture_output=True,
                           text=True, timeout=60)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        with open(calls) if os.path.exists(calls) else open(os.devnull) as f:
            return r.stdout, f.read().splitlines()

    @unittest.skipUnless(shutil.which("systemd-sysusers"), "systemd-sysusers not installed")
    def test_postinst_creates_the_user_and_enables_nothing(self):
        root = os.path.join(self.dir, "postinst-root")
        shutil.copytree(self.root, root)
        os.makedirs(os.path.join(root, "etc"), exist_ok=True)
        out, calls = self.run_postinst(root)
        with open(os.path.join(root, "etc/passwd")) as f:
            users = {line.split(":")[0]: line.strip().split(":") for line in f}
        self.assertIn("psfcam", users)
        self.assertEqual(users["psfcam"][5:], ["/var/lib/psfcamd", "/usr/sbin/nologin"])
        with open(os.path.join(root, "etc/group")) as f:
            groups = {line.split(":")[0]: line.strip().split(":")[3] for line in f}
        self.assertIn("psfcam", groups)
        self.assertEqual([g for g, members in groups.items() if "psfcam" in members.split(",")], [],
                         "the postinst put the service user in a device group")
        self.assertIn(f"systemd-tmpfiles --root={root} --create psfcam.conf", calls)
        for c in calls:
            self.assertFalse(re.match(r"(systemctl|deb-systemd-helper) .*(enable|start)", c), c)
            self.assertFalse(re.match(r"(udevadm|usermod|useradd|adduser|gpasswd)\b", c), c)
        self.assertIn("installed, not enabled", out)
        self.assertIn("/usr/share/psfcam/udev/60-psfcam.rules", out)

    @unittest.skipUnless(shutil.which("lintian"), "lintian not installed")
    def test_lintian_finds_no_errors(self):
        r = subprocess.run(["lintian", "--tag-display-limit", "0", self.deb], capture_output=True, text=True, timeout=300)
        tags = [line for line in r.stdout.splitlines() if re.match(r"^[EWIXP]: ", line)]
        print("\nlintian:\n" + "\n".join(tags))
        self.assertEqual([t for t in tags if t.startswith("E: ")], [], r.stdout + r.stderr)


if __name__ == "__main__":
    unittest.main()
