#!/usr/bin/env bash
# The main job, from a fresh clone: set-up, release build, then DPAIL on Maze2d-medium with the
# learner plus 2 actor processes on this host (shared-memory transport), using the quick config
# (about 6–7 minutes of training on 2 cores). SEED=… changes the seed; CONFIG=… the config
# (configs/maze2d-medium.toml is the full-quality one); the run goes to runs/main-seed$SEED.
# Then the paper's evaluation (5 seeds × 50 episodes) and the pictures.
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
target/release/dpail eval --run "$run" --episodes 50 --seeds 5
target/release/dpail plot "$run"
python3 - "$run" <<'PY'
import json, sys
run = sys.argv[1]
e = json.load(open(f"{run}/eval.json"))
f = lambda k: f"{e[k]['mean']:.3f} ± {e[k]['stderr']:.3f}"
print(f"[main] {e['env']}, snapshot version {e['version']}, {e['seeds']} seeds × {e['episodes']} episodes:")
print(f"[main]   score (success rate) {f('score')}, mode entropy {f('entropy')} (max {e['max_entropy']:.3f}), MMD {f('mmd')}")
print(f"[main] pictures: {run}/learning_curves.png, {run}/trajectories.png")
print(f"[main] run folder: {run} (config.toml, metrics.jsonl, eval.json, checkpoints/, policy.safetensors, logs/)")
PY
