"""`psfcam batch` against a real single-node SLURM that the test starts and stops: munged on a private
socket, slurmctld and slurmd as root on free loopback ports, a two-task job array, results checked.
Skips, saying why, where SLURM cannot start (not root, not installed, a daemon that will not come up)."""

import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import unittest

from batch_fixture import batch, provenance, simulate_sessions

SLURM_BINARIES = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SLURM_CONF = """ClusterName=psfcamtest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={d_port}
AuthType=auth/munge
AuthInfo=socket={dir}/munge/munge.sock
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation={dir}/state
SlurmdSpoolDir={dir}/spool
SlurmctldPidFile={dir}/slurmctld.pid
SlurmdPidFile={dir}/slurmd.pid
SlurmctldLogFile={dir}/slurmctld.log
SlurmdLogFile={dir}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN
PartitionName=psfcamtest Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""


class SlurmCluster:
    """munged + slurmctld + slurmd in a private folder; every daemon started is stopped by stop()."""

    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="psfcam-slurm-")
        self.procs = []
        self.env = dict(os.environ, SLURM_CONF=os.path.join(self.dir, "slurm.conf"))

    def start(self):
        d = self.dir
        for sub in ("munge", "state", "spool"):
            os.makedirs(os.path.join(d, sub), mode=0o700)
        key = os.path.join(d, "munge", "munge.key")
        with open(key, "wb") as f:
            f.write(os.urandom(1024))
        os.chmod(key, 0o400)
        with open(self.env["SLURM_CONF"], "w") as f:
            f.write(SLURM_CONF.format(host=socket.gethostname().split(".")[0], dir=d, ctld_port=free_port(),
                                      d_port=free_port(), cpus=os.cpu_count() or 1))
        sock = os.path.join(d, "munge", "munge.sock")
        self.spawn("munged", ["munged", "-F", "--force", "--socket=" + sock, "--key-file=" + key,
                              "--pid-file=" + os.path.join(d, "munge", "munged.pid"),
                              "--log-file=" + os.path.join(d, "munge", "munged.log"),
                              "--seed-file=" + os.path.join(d, "munge", "munged.seed")])
        self.wait(lambda: os.path.exists(sock), 10, "munged to create its socket")
        self.spawn("slurmctld", ["slurmctld", "-D", "-i", "-f", self.env["SLURM_CONF"]])
        self.spawn("slurmd", ["slurmd", "-D", "-f", self.env["SLURM_CONF"]])
        self.wait(self.node_idle, 60, "the node to be idle in sinfo")

    def spawn(self, name, argv):
        log = open(os.path.join(self.dir, name + ".out"), "wb")
        self.procs.append((name, subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self.env), log))

    def node_idle(self):
        r = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, env=self.env, timeout=10)
        return r.returncode == 0 and r.stdout.strip() == "idle"

    def wait(self, predicate, timeout, what):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for name, p, _ in self.procs:
                if p.poll() is not None:
                    raise unittest.SkipTest(f"SLURM cannot start here: {name} exited with {p.returncode}: "
                                            + self.tail(name))
            if predicate():
                return
            time.sleep(0.25)
        raise unittest.SkipTest(f"SLURM cannot start here: timed out waiting for {what}: " + self.tail("slurmd"))

    def tail(self, name):
        try:
            with open(os.path.join(self.dir, name + ".out"), errors="replace") as f:
                return f.read()[-1500:]
        except OSError:
            return ""

    def stop(self):
        for _, p, log in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
            log.close()
        self.procs = []
        shutil.rmtree(self.dir, ignore_errors=True)


class SlurmBatch(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        missing = [b for b in SLURM_BINARIES if not shutil.which(b)]
        if missing:
            raise unittest.SkipTest("SLURM is not installed (missing " + ", ".join(missing) + ")")
        if os.geteuid() != 0:
            raise unittest.SkipTest("slurmd needs root to start here")
        cls.cluster = SlurmCluster()
        try:
            cls.cluster.start()
        except BaseException:
            cls.cluster.stop()
            raise
        cls.dir = tempfile.mkdtemp(prefix="psfcam-slurm-batch-")

    @classmethod
    def tearDownClass(cls):
        cls.cluster.stop()
        shutil.rmtree(cls.dir, ignore_errors=True)

    def status(self, sessions):
        r = batch("status", "--set", "method=dog", *sessions, cwd=self.dir, env=self.cluster.env, json_output=True)
        self.assertEqual(r.returncode, 0, r.stderr)
        return json.loads(r.stdout)

    def test_a_two_task_job_array_processes_both_sessions(self):
        sessions = simulate_sessions(self.dir, 2)
        r = batch("--set", "method=dog", *sessions, cwd=self.dir, env=self.cluster.env)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        self.assertRegex(r.stdout, r"submitted job array \d+ \(2 task\(s\)\)")
        job = r.stdout.split("submitted job array ")[1].split()[0]

        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            states = [t["state"] for t in self.status(sessions)["tasks"]]
            if all(s in ("ok", "failed", "lost") for s in states):
                break
            time.sleep(0.5)
        status = self.status(sessions)
        self.assertEqual([t["state"] for t in status["tasks"]], ["ok", "ok"], json.dumps(status, indent=1))
        label = status["label"]
        for i, s in enumerate(sessions):
            p = provenance(s, label)
            self.assertEqual(p["scheduler"], {"kind": "slurm", "job": f"{job}_{i}"})
            self.assertEqual(p["set"], {"method": "dog"})
            with open(os.path.join(s, "reprocessed", label, "report.json")) as f:
                self.assertEqual(json.load(f)["method"], "dog")

        r = batch("--set", "method=dog", *sessions, cwd=self.dir, env=self.cluster.env)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        self.assertIn("2 current, 0 queued or running, 0 to run", r.stdout)
        self.assertNotIn("submitted", r.stdout)


if __name__ == "__main__":
    unittest.main()
