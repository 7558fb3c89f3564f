#!/usr/bin/env bash
# Regenerates the shipped aperture bank config/apertures/: one genetic search (Table 3.1 settings,
# criterion eq 3.15 at blur 26 px, shot-noise model: under same_sigma the search converges to a pinhole) per noise level, a coded pair for DFD
# (sigma 0.005, shot-noise model), and index.json listing them. Deterministic: seed 1.
#
#   scripts/make-aperture-bank.sh [BUILD_DIR]     (default build/release; needs the psfcam tool)
#
# About 10-20 s per pattern on a 2-core machine in a Release build.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:-$here/build/release}"
psfcam="$build/tools/psfcam"
out="$here/config/apertures"
[ -x "$psfcam" ] || { echo "no psfcam tool at $psfcam (build the psfcam target first)" >&2; exit 2; }
mkdir -p "$out"

sigmas=(0.0001 0.001 0.002 0.005 0.008 0.01 0.02 0.03)
entries=()
for s in "${sigmas[@]}"; do
  echo "sigma $s" >&2
  "$psfcam" --quiet aperture optimize --sigma "$s" --seed 1 --threads 2 --set noise_model=shot --out "$out/sigma-$s" >&2
  entries+=("{\"sigma\": $s, \"file\": \"sigma-$s.json\", \"png\": \"sigma-$s.png\", \"kind\": \"single\"}")
done
echo "coded pair (sigma 0.005)" >&2
# Pair search budget: S 300, M 40, G 15 on 11x11 (a pair evaluation costs 58 small FFTs), then
# gradient refinement at 22x22 and 33x33.
"$psfcam" --quiet aperture optimize --pair --sigma 0.005 --seed 1 --threads 2 --out "$out/pair" \
  --set population=300 --set keep=40 --set generations=15 >&2

{
  echo "{"
  echo "  \"format\": \"psfcam-aperture-bank/1\","
  echo "  \"description\": \"Apertures optimised by scripts/make-aperture-bank.sh (Table 3.1 genetic search, eq 3.15). select_bank_pattern picks the nearest sigma on a log scale.\","
  echo "  \"patterns\": ["
  for i in "${!entries[@]}"; do
    sep=","; [ "$i" -eq $((${#entries[@]} - 1)) ] && sep=""
    echo "    ${entries[$i]}$sep"
  done
  echo "  ],"
  echo "  \"pairs\": [{\"sigma\": 0.005, \"a\": \"pair-A.json\", \"b\": \"pair-B.json\", \"kind\": \"pair\"}]"
  echo "}"
} > "$out/index.json.tmp"
mv "$out/index.json.tmp" "$out/index.json"
echo "wrote $out/index.json" >&2
