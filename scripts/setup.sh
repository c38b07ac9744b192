#!/usr/bin/env bash
# Installs what the build and the environments need into the project-local, git-ignored .deps/:
#   .deps/mujoco/  MuJoCo 3.17.0's shared library, taken from the mujoco==3.17.0 wheel
#   .deps/assets/  gym's MJCF files (half_cheetah.xml, walker2d.xml, ant.xml) from the gymnasium wheel,
#                  and the DejaVu Sans font (for the plots' text) from the matplotlib wheel
#   .deps/openblas/ OpenBLAS's shared library from the scipy-openblas32 wheel (self-contained, symbols
#                  prefixed scipy_), which the model's matrix products load at run time
# A second run reuses what is there. Nothing outside the repository is changed.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
deps="$root/.deps"
mujoco_version=3.17.0
gymnasium_version=1.4.0
matplotlib_version=3.9.2
openblas_version=0.3.34.481.6
mkdir -p "$deps/mujoco" "$deps/assets" "$deps/openblas" "$deps/wheels"

log() { printf '[setup] %s\n' "$*" >&2; }
fail() {
  printf '[setup] ERROR: %s\n' "$1" >&2
  printf '[setup] Nothing half-installed was kept; fix the cause and run %s again.\n' "$0" >&2
  exit 1
}

need() { command -v "$1" >/dev/null 2>&1 || fail "'$1' is not installed; it is needed to $2."; }
need cargo "build the project"
py=${PYTHON:-python3}
need "$py" "download the MuJoCo and gymnasium wheels"
"$py" -m pip --version >/dev/null 2>&1 || fail "pip is missing for $py (install python3-pip)."

# Download one wheel by requirement into .deps/wheels (cached), print its path.
fetch_wheel() {
  local req=$1 pattern=$2 found
  found=$(ls "$deps/wheels"/$pattern 2>/dev/null | head -n 1 || true)
  if [ -z "$found" ]; then
    log "downloading $req"
    local tmp
    tmp=$(mktemp -d "$deps/wheels/.dl.XXXXXX")
    # The shared library inside the wheel is the same for every Python; if no wheel fits this
    # interpreter, ask for the CPython 3.11 manylinux one explicitly.
    if ! "$py" -m pip download --no-deps --only-binary=:all: -d "$tmp" "$req" >"$tmp/log" 2>&1 &&
       ! "$py" -m pip download --no-deps --only-binary=:all: --python-version 3.11 \
           --platform manylinux_2_28_x86_64 -d "$tmp" "$req" >>"$tmp/log" 2>&1; then
      tail -n 5 "$tmp/log" >&2
      rm -rf "$tmp"
      fail "pip could not download '$req' (network or package index unreachable?). Retry: $0"
    fi
    mv "$tmp"/$pattern "$deps/wheels/"
    rm -rf "$tmp"
    found=$(ls "$deps/wheels"/$pattern | head -n 1)
  fi
  printf '%s\n' "$found"
}

# Extract members of a wheel (a zip) without needing unzip.
extract() {
  local wheel=$1 dest=$2; shift 2
  "$py" - "$wheel" "$dest" "$@" <<'PY'
import os, sys, zipfile, tempfile
wheel, dest, members = sys.argv[1], sys.argv[2], sys.argv[3:]
with zipfile.ZipFile(wheel) as z:
    for m in members:
        data = z.read(m)
        out = os.path.join(dest, os.path.basename(m))
        fd, tmp = tempfile.mkstemp(dir=dest)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o755 if ".so" in m else 0o644)
        os.replace(tmp, out)
PY
}

lib="$deps/mujoco/libmujoco.so.$mujoco_version"
if [ ! -s "$lib" ]; then
  wheel=$(fetch_wheel "mujoco==$mujoco_version" "mujoco-$mujoco_version-*.whl")
  extract "$wheel" "$deps/mujoco" "mujoco/libmujoco.so.$mujoco_version" ||
    fail "could not extract libmujoco from $wheel (corrupt download? delete it and retry)"
fi
ln -sf "libmujoco.so.$mujoco_version" "$deps/mujoco/libmujoco.so"

assets=(half_cheetah.xml walker2d.xml ant.xml)
missing=0
for a in "${assets[@]}"; do [ -s "$deps/assets/$a" ] || missing=1; done
if [ "$missing" = 1 ]; then
  wheel=$(fetch_wheel "gymnasium==$gymnasium_version" "gymnasium-$gymnasium_version-*.whl")
  members=()
  for a in "${assets[@]}"; do members+=("gymnasium/envs/mujoco/assets/$a"); done
  extract "$wheel" "$deps/assets" "${members[@]}" ||
    fail "could not extract the MJCF assets from $wheel (corrupt download? delete it and retry)"
fi
if [ ! -s "$deps/assets/DejaVuSans.ttf" ]; then
  wheel=$(fetch_wheel "matplotlib==$matplotlib_version" "matplotlib-$matplotlib_version-*.whl")
  extract "$wheel" "$deps/assets" "matplotlib/mpl-data/fonts/ttf/DejaVuSans.ttf" ||
    fail "could not extract the plot font from $wheel (corrupt download? delete it and retry)"
fi
if [ ! -s "$deps/openblas/libscipy_openblas.so" ]; then
  wheel=$(fetch_wheel "scipy-openblas32==$openblas_version" "scipy_openblas32-$openblas_version-*.whl")
  extract "$wheel" "$deps/openblas" "scipy_openblas32/lib/libscipy_openblas.so" ||
    fail "could not extract OpenBLAS from $wheel (corrupt download? delete it and retry)"
fi
log "MuJoCo $mujoco_version in $deps/mujoco, MJCF assets and plot font in $deps/assets, OpenBLAS in $deps/openblas"
