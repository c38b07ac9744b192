#!/usr/bin/env bash
# The main job, from a fresh clone: set-up, release build, then DPAIL on Maze2d-medium with the
# learner plus 2 actor processes on this host (shared-memory transport), using the quick config
# (about 10 minutes of training on 2 cores). SEED=… changes the seed; CONFIG=… the config
# (configs/maze2d-medium.toml is the full-quality one); the run goes to runs/main-seed$SEED.
# Evaluation and plots join here with the evaluation issue.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bin dpail
seed=${SEED:-0}
config=${CONFIG:-configs/maze2d-medium-quick.toml}
run=runs/main-seed$seed
if [ -d "$run/checkpoints" ] && [ -z "${FRESH:-}" ]; then
  echo "[main] resuming $run (FRESH=1 starts over)"
  target/release/dpail train --resume --run-dir "$run" --actors 2 --listen 127.0.0.1:0
else
  rm -rf "$run"
  target/release/dpail train --config "$config" --run-dir "$run" --actors 2 --listen 127.0.0.1:0 \
    --set learner.seed="$seed" --set demos.seed="$seed"
fi
echo "[main] run folder: $run (config.toml, metrics.jsonl, checkpoints/, policy.safetensors, logs/)"
