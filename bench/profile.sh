#!/bin/sh
# bench/profile.sh [BUILD] [STACK]: where `psfcam process sweep` spends its time, sampled with perf
# (Debian linux-perf): counters (task clock, page faults, context switches), the share of samples
# per library, the hottest functions, and the inclusive share of psfcam's own stage functions.
# STACK is a session folder or TIFF stack; without it a 1280×1024 staircase sweep is simulated.
# Not part of `make bench`: perf needs kernel.perf_event_paranoid ≤ 2 and is not on every machine.
set -eu
BUILD=${1:-build/release}
STACK=${2:-}
PSFCAM="$BUILD/tools/psfcam"
command -v perf >/dev/null || { echo "profile.sh: perf is not installed (apt-get install linux-perf)" >&2; exit 1; }
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
if [ -z "$STACK" ]; then
  "$PSFCAM" --quiet simulate staircase --mode sweep --out "$WORK/stack" >/dev/null
  STACK="$WORK/stack"
fi
"$PSFCAM" --quiet process sweep -i "$STACK" -o "$WORK/warm" >/dev/null  # page cache, FFTW/OpenCV first use
echo "== counters (perf stat) =="
perf stat -e task-clock,page-faults,context-switches,cpu-migrations -- \
  "$PSFCAM" --quiet process sweep -i "$STACK" -o "$WORK/stat" 2>&1 >/dev/null | grep -E "task-clock|faults|switches|migrations|elapsed|user|sys"
echo "== stage wall times (report.json) =="
/usr/bin/python3 - "$WORK/stat/report.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
print(f"total {r['total_ms']:.0f} ms: " + ", ".join(f"{s['name']} {s['ms']:.0f}" for s in r["stages"]))
PY
perf record -q -F 299 --call-graph dwarf,16384 -o "$WORK/perf.data" -- \
  "$PSFCAM" --quiet process sweep -i "$STACK" -o "$WORK/rec" >/dev/null 2>&1
echo "== samples per library (self) =="
perf report -i "$WORK/perf.data" --no-children --sort dso -g none --stdio 2>/dev/null | grep "%" | head -10
echo "== hottest functions (self) =="
perf report -i "$WORK/perf.data" --no-children --sort symbol -g none --stdio 2>/dev/null | grep "%" | head -15 | cut -c1-140
echo "== psfcam functions (inclusive, all threads) =="
perf report -i "$WORK/perf.data" --children --sort symbol -g none --stdio 2>/dev/null | grep "%" |
  grep -E "psfcam::(pipeline|imageio)::[a-z_:]*( |\\(|\\[)" | head -25 | cut -c1-140
