#!/usr/bin/env bash
# make demo: start psfcamd on the simulated rig with the browser viewer on, run a scripted sweep
# capture through its socket, print the viewer's URL and the session folder. Leaves the demo folder
# in place for a look; stops the daemon (on a terminal, once Enter is pressed).
# PSFCAM_DEMO_HTTP=HOST:PORT picks the viewer's address (default 127.0.0.1:8080).
set -euo pipefail
build=${1:-build/default}
root=$(cd "$(dirname "$0")/.." && pwd)
demo=$(mktemp -d /tmp/psfcam-demo-XXXXXX)
sock="$demo/psfcamd.sock"
http=${PSFCAM_DEMO_HTTP:-127.0.0.1:8080}
# The simulated prototype-1 rig, with its staircase placed 0.45-1.5 m away: inside the 0.4 m -> infinity
# sweep the rig is built for (the profile's own scene is scaled for the unit tests' 28-frame stacks).
python3 - "$root/config/rigs/sim-voicecoil.json" "$demo/rig.json" <<'PY'
import json, sys
rig = json.load(open(sys.argv[1]))
rig["scene"].update({"near_m": 0.45, "far_m": 1.5})
json.dump(rig, open(sys.argv[2], "w"), indent=1)
PY
cat > "$demo/psfcamd.json" <<JSON
{
  "socket": "$sock",
  "data_dir": "$demo/data",
  "rig": "$demo/rig.json",
  "aperture_bank": "$root/config/apertures",
  "log_level": "info",
  "http": {"enabled": true, "listen": "$http"}
}
JSON
"$build/daemon/psfcamd" --config "$demo/psfcamd.json" > "$demo/psfcamd.log" 2>&1 &
pid=$!
cleanup() { kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; }
trap cleanup EXIT
for _ in $(seq 100); do [ -S "$sock" ] && break; sleep 0.1; done
if [ ! -S "$sock" ]; then echo "psfcamd did not start:"; cat "$demo/psfcamd.log"; exit 1; fi

psfcam="$build/tools/psfcam --socket $sock"
echo "== viewer: http://$http/ (open it now to watch the capture live)"
if [ -t 0 ]; then read -r -p "press Enter to start the capture " _; fi
echo "== psfcam status"
$psfcam status
echo "== psfcam plan sweep (0.4 m to infinity)"
$psfcam plan sweep --set z_min_m=0.4 | head -12
echo "== scripted session (clients/python/examples/sweep_session.py)"
python3 "$root/clients/python/examples/sweep_session.py" --socket "$sock" --out "$demo/download"
session=$($psfcam --json sessions | python3 -c 'import json,sys; print(json.load(sys.stdin)[0]["session"])')
echo "== session folder: $demo/data/sessions/$session"
ls -l "$demo/data/sessions/$session"
echo "== the refocusable result: http://$http/#session=$session"
if [ -t 0 ]; then read -r -p "press Enter to stop the daemon " _; fi
$psfcam shutdown
wait "$pid" || true
trap - EXIT
echo "demo folder: $demo (daemon log: $demo/psfcamd.log)"
