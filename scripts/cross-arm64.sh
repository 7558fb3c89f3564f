#!/usr/bin/env bash
# make cross-arm64: build psfcamd, psfcam and the unit suites for 64-bit Arm (aarch64) on a Debian 12
# x86-64 host, run the suites under qemu-user, and report the binaries' type, stripped size and the
# daemon's start-up time (emulated). Tens of minutes on two cores: not part of `make test`.
#
# Installs what is missing, like install-deps.sh: the host packages crossbuild-essential-arm64 and
# qemu-user-static, and the arm64 architecture for apt. The target's libraries are Debian's arm64
# packages unpacked into build/arm64-sysroot (apt-get download + dpkg -x; the host stays untouched):
# several the build needs (libopencv-dev, and libgdal32 under libopencv-imgcodecs406) are not
# Multi-Arch: same, so they cannot be installed as :arm64 next to the amd64 ones, and every :arm64
# install would move the host's shared libraries to the arm64 archive's versions.
#
# Environment: JOBS (build and test parallelism, default nproc); ARM64_UNITS (the unit suites to
# build and run, default all of tests/unit/); ARM64_SKIP_TESTS=1 builds only the two programs.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
jobs=${JOBS:-$(nproc)}
build=build/arm64
sysroot=$root/build/arm64-sysroot
debs=$root/build/arm64-debs
triplet=aarch64-linux-gnu
# What the arm64 build links against: the amd64 build's -dev packages (install-deps.sh), without the
# benchmark library (no benchmarks in this build). apt resolves their dependencies for arm64.
arm64_packages=(
  libopencv-dev libopencv-contrib-dev libfftw3-dev libspdlog-dev nlohmann-json3-dev libcli11-dev
  libasio-dev libtiff-dev libpng-dev libjpeg-dev libsystemd-dev libboost-dev
  libaravis-dev libcamera-dev libusb-1.0-0-dev libmodbus-dev libgpiod-dev
  libgtest-dev libgmock-dev
)
# The cross toolchain brings its own C library and C++ runtime headers; the sysroot's would compete.
toolchain_provided='^(libc6-dev|libc-dev-bin|linux-libc-dev|libcrypt-dev|libnsl-dev|rpcsvc-proto|libstdc\+\+-12-dev|libgcc-12-dev|gcc-12|g\+\+-12|cpp-12|binutils.*)[:=]'
host_packages=(crossbuild-essential-arm64 qemu-user-static cmake ninja-build pkg-config python3 file)

log() { echo "cross-arm64: $*"; }
sudo_cmd=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "cross-arm64: not root and no sudo" >&2; exit 1; }
  sudo_cmd=(sudo)
fi
export DEBIAN_FRONTEND=noninteractive

# --- host packages and the arm64 architecture ---------------------------------------------------
missing=()
for p in "${host_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
need_update=0
if ! dpkg --print-foreign-architectures | grep -qx arm64; then
  log "adding the arm64 architecture (dpkg --add-architecture arm64)"
  "${sudo_cmd[@]}" dpkg --add-architecture arm64
  need_update=1
fi
apt-cache show libc6:arm64 >/dev/null 2>&1 || need_update=1
[ ${#missing[@]} -eq 0 ] || need_update=1
[ $need_update -eq 0 ] || "${sudo_cmd[@]}" apt-get update -q
if [ ${#missing[@]} -gt 0 ]; then
  log "installing ${missing[*]}"
  # --no-remove: never take an amd64 package away for a cross tool.
  "${sudo_cmd[@]}" apt-get install -y -q --no-install-recommends --no-remove "${missing[@]}"
else
  log "host packages present (${host_packages[*]})"
fi

# --- the arm64 sysroot ----------------------------------------------------------------------------
# apt resolves the packages as it would on an empty arm64 Debian 12 (a blank dpkg status file), which
# gives the closure with exact versions; nothing is installed.
resolve_dir=$(mktemp -d)
trap 'rm -rf "$resolve_dir"' EXIT
: > "$resolve_dir/status"
apt_arm64=(-o Dir::State::status="$resolve_dir/status" -o APT::Architecture=arm64
           -o APT::Architectures::=arm64 -o APT::Architectures::=all)
apt-get install -s -q --no-install-recommends "${apt_arm64[@]}" "${arm64_packages[@]}" > "$resolve_dir/plan" ||
  { cat "$resolve_dir/plan"; echo "cross-arm64: apt could not resolve the arm64 packages" >&2; exit 1; }
sed -nE 's/^Inst ([^ ]+) \(([^ ]+) .*\[([a-z0-9]+)\]\).*/\1:\3=\2/p' "$resolve_dir/plan" |
  sed 's/:all=/=/' | grep -Ev "$toolchain_provided" | sort > "$resolve_dir/packages"
if [ -f "$sysroot/.packages" ] && cmp -s "$sysroot/.packages" "$resolve_dir/packages"; then
  log "sysroot up to date ($(wc -l < "$sysroot/.packages") arm64 packages in $sysroot)"
else
  mkdir -p "$debs"
  apt-get download --print-uris "${apt_arm64[@]}" $(cat "$resolve_dir/packages") > "$resolve_dir/uris"
  # Download what build/arm64-debs does not hold yet (file name: NAME_VERSION_ARCH.deb, ':' as %3a).
  fetch=()
  while read -r _ file _ _; do
    [ -f "$debs/$file" ] && continue
    IFS=_ read -r name version arch <<< "${file%.deb}"
    version=${version//%3a/:}
    if [ "$arch" = all ]; then fetch+=("$name=$version"); else fetch+=("$name:$arch=$version"); fi
  done < "$resolve_dir/uris"
  if [ ${#fetch[@]} -gt 0 ]; then
    log "downloading ${#fetch[@]} of $(wc -l < "$resolve_dir/packages") arm64 packages into $debs"
    (cd "$debs" && apt-get download -q "${apt_arm64[@]}" "${fetch[@]}" > /dev/null)
  fi
  # Packages only added: unpack those on top; any removed or at another version: start afresh.
  unpack=$(cat "$resolve_dir/packages")
  if [ -f "$sysroot/.packages" ] && [ -z "$(comm -13 "$resolve_dir/packages" "$sysroot/.packages")" ]; then
    unpack=$(comm -23 "$resolve_dir/packages" "$sysroot/.packages")
  else
    rm -rf "$sysroot"
  fi
  log "unpacking $(echo "$unpack" | wc -l) packages into $sysroot"
  mkdir -p "$sysroot"
  while read -r _ file _ _; do
    IFS=_ read -r name _ _ <<< "$file"
    if echo "$unpack" | sed -E 's/[:=].*//' | grep -Fxq "$name"; then dpkg-deb -x "$debs/$file" "$sysroot"; fi
  done < "$resolve_dir/uris"
  # Absolute links point into the sysroot, not at the host's files.
  find "$sysroot" -type l -lname '/*' ! -lname "$sysroot/*" | while read -r link; do
    ln -sfn "$sysroot$(readlink "$link")" "$link"
  done
  # Links that maintainer scripts would make (update-alternatives): BLAS and LAPACK.
  for alt in blas lapack; do
    for lib in "$sysroot/usr/lib/$triplet/$alt"/lib*.so*; do
      [ -e "$lib" ] || continue
      target="$sysroot/usr/lib/$triplet/$(basename "$lib")"
      [ -e "$target" ] || ln -s "$alt/$(basename "$lib")" "$target"
    done
  done
  cp "$resolve_dir/packages" "$sysroot/.packages"
  log "sysroot ready: $(wc -l < "$sysroot/.packages") arm64 packages, $(du -sh "$sysroot" | cut -f1)"
fi

# --- configure and build --------------------------------------------------------------------------
export PSFCAM_CCACHE=${PSFCAM_CCACHE-$(command -v ccache || true)}
cmake --preset arm64 > "$resolve_dir/configure.log" ||
  { cat "$resolve_dir/configure.log"; exit 1; }
echo "== configured $build with: $(sed -nE 's/^PSFCAM_WITH_([A-Z]+):BOOL=ON$/\1/p' "$build/CMakeCache.txt" | tr 'A-Z\n' 'a-z ')"
units=${ARM64_UNITS:-$(for d in tests/unit/*/; do ls "$d"*_test.cpp >/dev/null 2>&1 && echo "unit_$(basename "$d")"; done)}
log "building psfcamd psfcam (-j $jobs)"
start=$(date +%s)
cmake --build --preset arm64 -j "$jobs" --target psfcamd psfcam
# Each suite on its own: one that does not build for arm64 is reported and the others still run.
built=() unbuilt=()
if [ "${ARM64_SKIP_TESTS:-0}" != 1 ]; then
  for u in $units; do
    log "building $u"
    if cmake --build --preset arm64 -j "$jobs" --target "$u"; then built+=("$u"); else unbuilt+=("$u"); fi
  done
fi
log "build: $(( $(date +%s) - start )) s${unbuilt:+; did not build: ${unbuilt[*]}}"

# --- the binaries ---------------------------------------------------------------------------------
strip=${triplet}-strip
echo "== arm64 binaries"
for exe in "$build/daemon/psfcamd" "$build/tools/psfcam"; do
  file -b "$exe" | cut -d, -f1-2,5 | sed "s|^|$(basename "$exe"): |"
  "$strip" -o "$resolve_dir/stripped" "$exe"
  printf '%s: %s bytes, stripped %s bytes (%s MiB)\n' "$(basename "$exe")" "$(stat -c %s "$exe")" \
    "$(stat -c %s "$resolve_dir/stripped")" "$(awk -v b="$(stat -c %s "$resolve_dir/stripped")" 'BEGIN{printf "%.2f", b/1048576}')"
done

# --- start-up time under qemu ---------------------------------------------------------------------
qemu=$(command -v qemu-aarch64-static || command -v qemu-aarch64 || true)
if [ -z "$qemu" ]; then
  log "no qemu-aarch64: binaries built, nothing run"
  exit 0
fi
run=("$qemu" -L "$sysroot")
echo "== start-up under qemu-user (emulated on $(uname -m), not a board's time)"
python3 - "${run[@]}" "$build/daemon/psfcamd" <<'PY'
import subprocess, sys, time
times = []
for _ in range(3):
    t0 = time.monotonic()
    subprocess.run(sys.argv[1:] + ["--help"], check=True, capture_output=True)
    times.append(time.monotonic() - t0)
print(f"psfcamd --help (load, parse options, exit): {sorted(times)[1]:.2f} s (median of 3)")
PY
# Launch on the simulated rig until the socket answers system.status, three times.
python3 - "${run[*]}" "$build/daemon/psfcamd" "$root" <<'PY'
import json, os, shlex, socket, subprocess, sys, tempfile, time
run, daemon, root = shlex.split(sys.argv[1]), sys.argv[2], sys.argv[3]
times = []
for attempt in range(3):
    with tempfile.TemporaryDirectory(prefix="psfcam-arm64-") as tmp:
        sock = os.path.join(tmp, "psfcamd.sock")
        config = {"socket": sock, "data_dir": os.path.join(tmp, "data"),
                  "rig": os.path.join(root, "config/rigs/sim-voicecoil.json"),
                  "aperture_bank": os.path.join(root, "config/apertures"), "log_level": "warn"}
        with open(os.path.join(tmp, "psfcamd.json"), "w") as f:
            json.dump(config, f)
        log = open(os.path.join(tmp, "psfcamd.log"), "w")
        t0 = time.monotonic()
        proc = subprocess.Popen(run + [daemon, "--config", os.path.join(tmp, "psfcamd.json")],
                                stdout=log, stderr=subprocess.STDOUT)
        state = None
        while time.monotonic() - t0 < 120 and proc.poll() is None:
            try:
                with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                    s.settimeout(30)
                    s.connect(sock)
                    s.sendall(b'{"jsonrpc":"2.0","id":1,"method":"system.status"}\n')
                    buf = b""
                    while not buf.endswith(b"\n"):
                        chunk = s.recv(65536)
                        if not chunk:
                            break
                        buf += chunk
                    reply = json.loads(buf)
                    if "result" in reply:
                        state = reply["result"].get("state")
                        break
            except (OSError, ValueError):
                time.sleep(0.02)
        elapsed = time.monotonic() - t0
        proc.terminate()
        proc.wait(timeout=60)
        if state is None:
            print(f"psfcamd did not answer system.status within {elapsed:.0f} s:")
            print(open(os.path.join(tmp, "psfcamd.log")).read())
            sys.exit(1)
        times.append(elapsed)
        print(f"psfcamd launch -> system.status answered ({state}): {elapsed:.2f} s")
times.sort()
print(f"psfcamd start-up (sim-voicecoil rig, median of 3): {times[1]:.2f} s")
PY

# --- unit suites under qemu -----------------------------------------------------------------------
[ "${ARM64_SKIP_TESTS:-0}" = 1 ] && exit 0
[ ${#built[@]} -gt 0 ] || { log "no unit suite built"; exit 1; }
regex="^($(IFS='|'; echo "${built[*]}"))\\."
log "running ${built[*]} under qemu: ctest --preset arm64 -R '$regex' -j $jobs"
start=$(date +%s)
rc=0
ctest --preset arm64 -R "$regex" -j "$jobs" --output-junit "$root/$build/unit-tests.xml" || rc=$?
log "tests: $(( $(date +%s) - start )) s (exit $rc)"
echo "== unit suites under qemu-user"
python3 - "$root/$build/unit-tests.xml" <<'PY'
import collections, sys, xml.etree.ElementTree as ET
counts = collections.defaultdict(collections.Counter)
for case in ET.parse(sys.argv[1]).getroot().iter("testcase"):
    suite = case.get("name").split(".")[0]
    status = case.get("status") or ("failed" if case.find("failure") is not None else "run")
    counts[suite]["passed" if status == "run" else status] += 1
for suite, c in sorted(counts.items()):
    print(f"{suite}: {c['passed']}/{sum(c.values())} passed" +
          "".join(f", {n} {k}" for k, n in sorted(c.items()) if k != "passed"))
PY
[ ${#unbuilt[@]} -eq 0 ] || { log "did not build for arm64: ${unbuilt[*]}"; rc=1; }
exit $rc
