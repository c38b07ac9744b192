#!/usr/bin/env bash
# The main job, from a fresh clone: set-up, release build, then the Maze2d-medium expert
# demonstrations (15 episodes over the 3 goals). Later stages (train learner + actors, evaluate,
# plot) join here as they land. Pass SEED=… to change the seed; outputs go under runs/.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bin dpail
seed=${SEED:-0}
out=runs/demos/maze2d-medium-v1-seed$seed.safetensors
if [ -s "$out" ] && target/release/dpail demos info "$out" >/dev/null 2>&1; then
  echo "[main] reusing $out"
else
  target/release/dpail demos generate --config configs/maze2d-medium.toml --seed "$seed" --out "$out"
fi
target/release/dpail demos info "$out"
echo "[main] Maze2d-medium expert demonstrations: $out"
