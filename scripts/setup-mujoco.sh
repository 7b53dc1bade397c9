#!/usr/bin/env bash
# Fetches the MuJoCo 3.17.0 C library (library + headers) from its hash-pinned PyPI wheel into
# third_party/mujoco, the folder .cargo/config.toml points mujoco-rs at. Idempotent.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
dest="$root/third_party/mujoco"
version=3.17.0
if [ -e "$dest/lib/libmujoco.so.$version" ] && [ -e "$dest/lib/libmujoco.so" ]; then
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# An unpinned `mujoco` does not install here (its newest wheel needs an unpublished mujoco-core),
# so the exact wheel is named by its sha256 and pip refuses anything else.
echo "mujoco==$version --hash=sha256:d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874" > "$tmp/req.txt"
python3 -m pip download --quiet --no-deps --only-binary=:all: --require-hashes \
  --python-version 3.11 --implementation cp --abi cp311 --platform manylinux_2_28_x86_64 \
  -r "$tmp/req.txt" -d "$tmp/wheel"
python3 - "$tmp/wheel" "$tmp/x" <<'PY'
import sys, zipfile, glob
whl = glob.glob(sys.argv[1] + "/mujoco-*.whl")[0]
with zipfile.ZipFile(whl) as z:
    for n in z.namelist():
        if n.startswith("mujoco/libmujoco") or n.startswith("mujoco/include/mujoco/"):
            z.extract(n, sys.argv[2])
PY
mkdir -p "$dest/lib" "$dest/include"
cp -a "$tmp"/x/mujoco/libmujoco.so* "$dest/lib/"
cp -a "$tmp"/x/mujoco/include/mujoco "$dest/include/"
ln -sf "libmujoco.so.$version" "$dest/lib/libmujoco.so"
echo "MuJoCo $version installed in $dest"
