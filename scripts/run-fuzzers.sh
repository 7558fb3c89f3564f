#!/usr/bin/env bash
# Runs every libFuzzer target in BUILD/tests/fuzz for SECONDS each, starting from the committed
# seed corpus; any crash fails the run (its reproducer is kept under tests/fuzz/crashes/).
set -euo pipefail
build=${1:-build/fuzz}
seconds=${2:-60}
root=$(cd "$(dirname "$0")/.." && pwd)
status=0
# A request whose params nest 140 000 arrays (280 kB; parsed without the depth limit it overflows
# the stack) joins the protocol corpus; it is written here rather than committed.
mkdir -p "$root/tests/fuzz/corpus-fuzz_protocol"
python3 -c 'd=140000;print("{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":\"x\",\"params\":{\"a\":"+"["*d+"]"*d+"}}")' \
  > "$root/tests/fuzz/corpus-fuzz_protocol/deep-140000"
for target in "$build"/tests/fuzz/fuzz_*; do
  [ -x "$target" ] || continue
  name=$(basename "$target")
  corpus="$root/tests/fuzz/corpus-$name"
  mkdir -p "$corpus" "$root/tests/fuzz/crashes"
  seeds="$root/tests/fuzz/seeds/${name#fuzz_}"
  echo "fuzz: $name for $seconds s"
  if ! "$target" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
      -artifact_prefix="$root/tests/fuzz/crashes/$name-" "$corpus" ${seeds:+$( [ -d "$seeds" ] && echo "$seeds")} \
      > "$build/$name.log" 2>&1; then
    echo "fuzz: $name FOUND A PROBLEM:"; tail -40 "$build/$name.log"; status=1
  else
    grep -E "stat::number_of_executed_units|Done" "$build/$name.log" | tail -2
  fi
done
exit $status
