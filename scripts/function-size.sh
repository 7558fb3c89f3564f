#!/usr/bin/env bash
# Fails when a function outside the tests and benchmarks is longer than 80 lines (clang-tidy's
# readability-function-size, from the default build's compile commands). `make function-size`.
set -euo pipefail
cd "$(dirname "$0")/.."
jobs="${JOBS:-$(nproc)}"
build=build/default
[ -f "$build/compile_commands.json" ] || { echo "function-size: run 'make build' first" >&2; exit 2; }
config='{Checks: "-*,readability-function-size", CheckOptions: [{key: readability-function-size.LineThreshold, value: 80}]}'
out=$(mktemp)
trap 'rm -f "$out"' EXIT
git ls-files '*.cpp' | grep -Ev '^(tests|bench)/|_test\.cpp$' |
  xargs -P "$jobs" -n 4 clang-tidy -p "$build" --quiet --config="$config" \
    --header-filter="^$(pwd)/([a-z_]+/(include|src)/|tools/)" --warnings-as-errors='readability-function-size' >"$out" 2>/dev/null || true
if grep -q "readability-function-size" "$out"; then
  grep -E "readability-function-size|lines including" "$out" >&2
  echo "function-size: the functions above are longer than 80 lines" >&2
  exit 1
fi
echo "function-size: no function outside tests and benchmarks is longer than 80 lines"
