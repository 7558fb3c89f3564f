#!/usr/bin/env bash
# bench/compare_builds.sh STACK RUNS PSFCAM... : `psfcam process sweep` on one stack with several
# psfcam binaries (e.g. a build before and after a change), runs interleaved so that a change in
# the machine's load falls on all of them alike. Prints per binary the medians of the wall time,
# the CPU time (all threads), the page faults, the peak RSS, the load time and every stage's time
# from report.json. Needs /usr/bin/time and python3.
set -euo pipefail
[ $# -ge 3 ] || { echo "usage: $0 STACK RUNS PSFCAM..." >&2; exit 2; }
stack=$1; runs=$2; shift 2
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for i in $(seq "$runs"); do
  for j in $(seq $#); do
    bin=${!j}
    /usr/bin/time -o "$work/time-$j-$i" -f "%e %U %S %R %M" \
      "$bin" --quiet process sweep -i "$stack" -o "$work/out-$j" >/dev/null
    cp "$work/out-$j/report.json" "$work/report-$j-$i.json"
  done
done
/usr/bin/python3 - "$work" "$runs" "$@" <<'PY'
import json, statistics as st, sys
work, runs, bins = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
for j, b in enumerate(bins, 1):
    t = [list(map(float, open(f"{work}/time-{j}-{i}").read().split())) for i in range(1, runs + 1)]
    r = [json.load(open(f"{work}/report-{j}-{i}.json")) for i in range(1, runs + 1)]
    stages = {}
    for x in r:
        for s in x["stages"]:
            stages.setdefault(s["name"], []).append(s["ms"])
    print(f"{b}\n  wall {st.median(x[0] for x in t):.2f} s, cpu {st.median(x[1] + x[2] for x in t):.2f} s, "
          f"page faults {st.median(x[3] for x in t):.0f}, peak rss {st.median(x[4] for x in t) / 1024:.0f} MB, "
          f"load {st.median(x['input']['load_ms'] for x in r):.0f} ms")
    print("  " + ", ".join(f"{k} {st.median(v):.0f}" for k, v in stages.items()))
PY
