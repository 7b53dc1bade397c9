#!/usr/bin/env bash
# Everything a fresh machine needs, from the project's own pinned files: the Debian packages for
# offscreen rendering (EGL on Mesa's llvmpipe) and for encoding recordings (ffmpeg), the MuJoCo
# library (hash-pinned wheel) and a release build of every binary.
set -euo pipefail
cd "$(dirname "$0")/.."
packages=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 fonts-dejavu-core ffmpeg)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "setup: the Debian packages ${missing[*]} are missing; run this script as root (or apt-get install them)" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
scripts/setup-mujoco.sh
cargo build --release --locked --workspace --bins
