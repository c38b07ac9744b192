#!/usr/bin/env bash
# Builds the dpail OCI image from this checkout's release build, without pulling any base
# image: FROM scratch with the stripped binary, the shared libraries `ldd` lists for it, for
# libmujoco and for OpenBLAS (with their paths), MuJoCo and OpenBLAS from .deps/ in
# /opt/dpail/lib, the shipped configs and datasets in /opt/dpail, and a passwd entry for uid
# 1000. Builds the binary first if it is not there.
#
#   deploy/container/build.sh [IMAGE]        (default localhost/dpail:latest)
#
# Podman reads CONTAINERS_CONF (deploy/podman/containers.conf on machines where crun or the
# default ulimits are refused); nothing outside the project is changed.
set -euo pipefail
cd "$(dirname "$0")/../.."
IMAGE=${1:-localhost/dpail:latest}
BIN=target/release/dpail
if [ ! -x "$BIN" ]; then
  scripts/setup.sh
  cargo build --release --locked --bin dpail
fi
ctx=$(mktemp -d)
trap 'rm -rf "$ctx"' EXIT
root=$ctx/rootfs
mkdir -p "$root/opt/dpail/bin" "$root/opt/dpail/lib" "$root/opt/dpail/data" "$root/etc" \
  "$root/tmp" "$root/var/lib/dpail"
chmod 1777 "$root/tmp"
# Debug info is most of the release binary's size; the symbols stay for backtraces.
strip --strip-debug -o "$root/opt/dpail/bin/dpail" "$BIN"
cp -L .deps/mujoco/libmujoco.so.* .deps/openblas/libscipy_openblas.so "$root/opt/dpail/lib/"
# The system libraries the three load, each at its own path (the loader's too).
for f in "$BIN" .deps/mujoco/libmujoco.so.* .deps/openblas/libscipy_openblas.so; do
  ldd "$f" | awk '$2 == "=>" && $3 ~ /^\// {print $3} $1 ~ /^\// {print $1}'
done | sort -u | grep -v -e '/\.deps/' -e libmujoco | while read -r lib; do
  cp -L --parents "$lib" "$root/"
done
# Names resolve from /etc/hosts (mounted by the runtime), then DNS; the user the image runs as.
printf 'hosts: files dns\n' > "$root/etc/nsswitch.conf"
printf 'root:x:0:0::/:/sbin/nologin\ndpail:x:1000:1000::/tmp:/sbin/nologin\n' > "$root/etc/passwd"
printf 'root:x:0:\ndpail:x:1000:\n' > "$root/etc/group"
cp -r configs "$root/opt/dpail/"
cp -r data/demos "$root/opt/dpail/data/"
rm -f "$root"/opt/dpail/data/demos/*.partial
cp deploy/container/Containerfile "$ctx/"
podman build --quiet -t "$IMAGE" -f "$ctx/Containerfile" "$ctx" >/dev/null
size=$(podman image inspect "$IMAGE" --format '{{.Size}}')
echo "built $IMAGE ($((size / 1000000)) MB)"
