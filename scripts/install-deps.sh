#!/usr/bin/env bash
# Install the Debian 12 packages psfcam builds and tests with, only those that are missing.
# Idempotent and non-interactive; runs `apt-get update` only when something has to be installed.
set -euo pipefail

packages=(
  build-essential cmake ninja-build pkg-config git
  libopencv-dev libopencv-contrib-dev libfftw3-dev libspdlog-dev nlohmann-json3-dev libcli11-dev
  libasio-dev libtiff-dev libpng-dev libjpeg-dev libsystemd-dev
  libaravis-dev aravis-tools libcamera-dev libusb-1.0-0-dev libmodbus-dev libgpiod-dev
  libgtest-dev libgmock-dev libbenchmark-dev
  clang libclang-rt-14-dev clang-format clang-tidy
  python3 python3-numpy python3-matplotlib python3-pymodbus
  python3-scipy python3-skimage python3-tifffile enfuse libtiff-tools
  socat systemd ccache
  libboost-dev chromium chromium-driver python3-selenium python3-websocket
  dpkg-dev lintian strace slurm-wlm munge
)

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#packages[@]} packages present"
  exit 0
fi

echo "install-deps: installing ${missing[*]}"
sudo_cmd=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "install-deps: not root and no sudo; install: ${missing[*]}" >&2; exit 1; }
  sudo_cmd=(sudo)
fi
export DEBIAN_FRONTEND=noninteractive
"${sudo_cmd[@]}" apt-get update -q
"${sudo_cmd[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}"
