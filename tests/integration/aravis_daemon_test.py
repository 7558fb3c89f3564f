#!/usr/bin/python3
"""A stack captured THROUGH psfcamd from Aravis' fake GigE Vision camera on 127.0.0.1.

The rig profile uses only hardware backends: the aravis camera and an fbdev aperture backed by a
file. The test starts the fake camera and the daemon (bounded waits), captures a coded pair (two
software-triggered exposures with the LCoS showing pattern A then B), and checks the session: two
frames with increasing frame ids and timestamps, the LCoS file holding the last pattern, and the
camera's counters in device.describe. Then it kills the fake camera and checks the daemon reports the
camera lost, restarts it and checks the daemon recovers. Everything started is stopped.

usage: aravis_daemon_test.py --psfcamd PATH --fake-camera PATH --client-dir DIR
"""
import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

SERIAL = "PSFCAMD1"


def wait_for(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            v = pred()
            if v:
                return v
        except Exception:  # noqa: BLE001 (the thing may not be up yet)
            pass
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def gvcp_port_free():
    """Nothing else (another fake camera) holds the GVCP port on loopback."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 3956))
        return True
    except OSError:
        return False
    finally:
        s.close()


def stop(proc):
    if proc and proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def rig_profile(lcos_file):
    return {
        "name": "it-aravis-fake",
        "description": "integration test: Aravis fake camera on loopback, file-backed LCoS",
        "optics": {"focal_length_mm": 9.0, "f_number": 1.4, "pixel_pitch_um": 2.2, "coc_px": 2.0,
                   "width": 256, "height": 192, "bit_depth": 16},
        "sensor": {"full_well_e": 10500, "read_noise_e": 3.0, "black_level_dn": 0,
                   "noise_calibration": [{"gain_db": 0, "sigma": 0.002}, {"gain_db": 10, "sigma": 0.01}]},
        "focus": {"mechanism": "sensor", "lens_sensor_mm_at_zero": 9.0, "mm_per_unit": 1.0},
        "devices": {
            # The loader fills absent device slots with {} (which make_rig rejects), so every slot is
            # given; focus, diffuser and trigger are simulated, camera and aperture are real backends.
            "diffuser": {"backend": "mock", "motorised": True},
            "trigger": {"backend": "mock", "lines": [{"name": "exposure", "output": True}]},
            "focus": {"backend": "mock", "min_mm": 0.0, "max_mm": 0.5, "max_speed_mm_s": 20.0, "park_mm": 0.0},
            "camera": {"backend": "aravis", "address": "127.0.0.1", "bit_depth": 16, "control_probe_ms": 300},
            "aperture": {"backend": "fbdev", "device": lcos_file, "create": True, "width": 64, "height": 64,
                         "bits_per_pixel": 8, "switch_latency_ms": 5, "max_rate_hz": 100},
        },
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--psfcamd", required=True)
    ap.add_argument("--fake-camera", required=True)
    ap.add_argument("--client-dir", required=True)
    args = ap.parse_args()
    sys.path.insert(0, args.client_dir)
    import psfcam  # noqa: E402

    tmp = tempfile.mkdtemp(prefix="psfcam-it-")
    fake = daemon = None
    try:
        wait_for(gvcp_port_free, 5, "UDP 127.0.0.1:3956 to be free (another GigE Vision device is there)")
        fake = subprocess.Popen([args.fake_camera, "-i", "127.0.0.1", "-s", SERIAL],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(0.7)
        lcos = os.path.join(tmp, "lcos.raw")
        with open(os.path.join(tmp, "rig.json"), "w") as f:
            json.dump(rig_profile(lcos), f)
        with open(os.path.join(tmp, "psfcamd.json"), "w") as f:
            json.dump({"socket": os.path.join(tmp, "psfcamd.sock"), "data_dir": os.path.join(tmp, "data"),
                       "rig": os.path.join(tmp, "rig.json"), "log_level": "warn"}, f)
        sock = os.path.join(tmp, "psfcamd.sock")
        daemon = subprocess.Popen([args.psfcamd, "--config", os.path.join(tmp, "psfcamd.json"),
                                   "--socket", sock, "--data-dir", os.path.join(tmp, "data")])
        wait_for(lambda: os.path.exists(sock) or daemon.poll() is not None, 20, "the daemon's socket")
        assert daemon.poll() is None, f"psfcamd exited with {daemon.returncode}"

        with psfcam.Client(sock, timeout=30) as c:
            cam = wait_for(lambda: c.call("device.describe", {"name": "camera"}), 10, "device.describe")
            assert cam["backend"] == "aravis", cam
            assert cam["serial"] == SERIAL, cam
            assert cam["connected"], cam

            final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
            assert final["state"] == "done", final
            session = final.get("session") or final.get("result", {}).get("session")
            assert session, final
            meta_path = os.path.join(tmp, "data", "sessions", session, "meta.json")
            with open(meta_path) as f:
                meta = json.load(f)
            frames = meta["frames"]
            assert len(frames) == 2, frames
            ids = [fr.get("frame_id", fr.get("sequence")) for fr in frames]
            assert ids[1] > ids[0], ids
            ts = [fr.get("sensor_timestamp_ns") for fr in frames]
            assert ts[1] > ts[0], ts
            with open(lcos, "rb") as f:
                panel = f.read()
            assert len(panel) == 64 * 64 and any(panel), "the LCoS file holds no pattern"
            counters = c.call("device.describe", {"name": "camera"})["counters"]
            assert counters["delivered"] >= 2, counters
            print("captured", len(frames), "frames through psfcamd; camera counters", counters)

            # Loss and recovery through the daemon.
            stop(fake)
            fake = None
            try:
                c.capture("coded_pair", {"exposure_us": 2000}, process=False)
            except psfcam.RpcError:
                pass
            status = wait_for(lambda: (s := c.call("system.status")) and s["state"] == "fault" and s, 15,
                              "the daemon to report the lost camera")
            assert "camera" in json.dumps(status), status
            wait_for(gvcp_port_free, 5, "the killed fake camera's port to be released")
            fake = subprocess.Popen([args.fake_camera, "-i", "127.0.0.1", "-s", SERIAL],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wait_for(lambda: c.call("system.status")["state"] == "idle", 30, "the daemon to reconnect the camera")
            final = c.capture("coded_pair", {"exposure_us": 2000}, process=False)
            assert final["state"] == "done", final
            print("recovered after the camera came back")
        return 0
    finally:
        stop(daemon)
        stop(fake)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
