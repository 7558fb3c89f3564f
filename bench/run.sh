#!/usr/bin/env bash
# make bench: every benchmark on this machine, one table. BUILD is a Release build folder.
set -uo pipefail
build=${1:-build/release}
root=$(cd "$(dirname "$0")/.." && pwd)
out="$build/bench-results.md"
: > "$out"
echo "# psfcam benchmarks — $(date -u +%Y-%m-%dT%H:%MZ), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" | tee -a "$out"

# Daemon round trip: start psfcamd on the simulated rig in a temp folder.
tmp=$(mktemp -d /tmp/psfcam-bench-XXXXXX)
cat > "$tmp/psfcamd.json" <<JSON
{"socket": "$tmp/psfcamd.sock", "data_dir": "$tmp/data", "rig": "$root/config/rigs/sim-voicecoil.json",
 "log_level": "warn", "limits": {"max_clients": 128}}
JSON
"$build/daemon/psfcamd" --config "$tmp/psfcamd.json" > "$tmp/psfcamd.log" 2>&1 &
pid=$!
for _ in $(seq 100); do [ -S "$tmp/psfcamd.sock" ] && break; sleep 0.1; done
"$build/bench/rpc_bench" "$tmp/psfcamd.sock" 50 200 | tee -a "$out"
kill "$pid"; wait "$pid" 2>/dev/null; rm -rf "$tmp"

# Sweep timing per sync strategy on the simulated rig (loads the other core for the last column).
[ -x "$build/bench/sync_timing" ] && "$build/bench/sync_timing" 3 | tee -a "$out"

# Memory soak: psfcamd's RSS over back-to-back processed 20-frame sweeps (PSFCAM_SOAK_CAPTURES, default 50).
/usr/bin/python3 "$root/bench/soak.py" "$build" --out "$build" | tee -a "$out"
# The same wait on sweeps whose range holds the scene (frames in focus, left unwarped).
/usr/bin/python3 "$root/bench/soak.py" "$build" --hold-scene --captures 16 | tee -a "$out"

# Live capture at 120 fps on the real-clock simulated camera: late, dropped, missing frames and the
# per-frame handling time over PSFCAM_LIVE_SOAK_SECONDS (default 60) of back-to-back sweeps.
/usr/bin/python3 "$root/bench/live_soak.py" "$build" --out "$build" | tee -a "$out"

# focus-stack, the focus-stacking tool users reach for, beside `psfcam process sweep` on one
# 20-frame 1280x1024 stack (FOCUS_STACK = its binary, built outside the repository: eval/README.md).
if [ -n "${FOCUS_STACK:-}" ]; then
  /usr/bin/python3 "$root/bench/focus_stack_peer.py" "$build" | tee -a "$out"
else
  echo "focus-stack: FOCUS_STACK not set, skipped" | tee -a "$out"
fi

# Google Benchmark executables (each prints its own table; --benchmark_min_time keeps runs short).
for b in "$build"/bench/*_bench; do
  name=$(basename "$b")
  [ "$name" = rpc_bench ] && continue
  [ -x "$b" ] || continue
  echo "## $name" | tee -a "$out"
  "$b" --benchmark_counters_tabular=true 2>&1 | tee -a "$out"
done
echo "results: $out"
