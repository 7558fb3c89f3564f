#!/usr/bin/env python3
"""A scripted capture session: plan a focal sweep, capture it, follow its progress, fetch results.

    python3 clients/python/examples/sweep_session.py --socket /run/psfcamd/psfcamd.sock --out /tmp/sweep
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import psfcam  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--socket", default=psfcam.DEFAULT_SOCKET)
    ap.add_argument("--z-min", type=float, default=0.4, help="nearest depth (m)")
    ap.add_argument("--z-max", type=float, default=None, help="farthest depth (m); default infinity")
    ap.add_argument("--out", default="", help="folder to download frames.tif and meta.json into")
    args = ap.parse_args()

    with psfcam.Client(args.socket) as cam:
        hello = cam.call("system.hello", {"client": "sweep_session.py"})
        print(f"connected to {hello['daemon']} {hello['daemon_version']} (protocol {hello['protocol']})")
        sweep = {"z_min_m": args.z_min, "z_max_m": args.z_max}
        plan = cam.call("capture.plan", {"mode": "sweep", "params": sweep})
        print(f"plan: {plan['frame_count']} frames, {plan['estimated_time_s']:.2f} s, feasible={plan['feasible']}")
        for v in plan["violations"]:
            print(f"  limit {v['limit']}: {v['message']}")
        if not plan["feasible"]:
            return 1
        cam.subscribe(["progress", "warning", "done"])
        job = cam.call("capture.start", {"mode": "sweep", "params": sweep})["job"]

        def show(ev):
            p = ev["params"]
            if ev["method"] == "event.progress":
                print(f"  {p.get('stage', '')}: {100 * p.get('fraction', 0):.0f} %")
            elif ev["method"] == "event.warning":
                print(f"  warning: {p['message']}")

        final = cam.wait_job(job, on_event=show)
        print(f"job {job}: {final['state']}")
        if final["state"] != "done":
            print(f"  error: {final['error']}")
            return 1
        session = final["session"]
        print(f"session {session} in {final['result']['path']}")
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            for f in ("frames.tif", "meta.json"):
                n = cam.download(session, f, os.path.join(args.out, f))
                print(f"  {f}: {n} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
