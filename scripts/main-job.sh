#!/usr/bin/env bash
# The main job, from a fresh clone: set-up, release build, then the README's Maze2d-medium row
# for one training seed (SEED, default 0) with configs/maze2d-medium-quick.toml:
#   1. Diffusion-BC, 32 000 steps (`dpail bc`): the start;
#   2. DPAIL from it, 40 iterations (`dpail train`: the learner plus 2 actor processes on this
#      host, shared-memory transport, collecting in lockstep so the run reproduces);
#   3. the paper's evaluation (5 seeds × 50 episodes) of both, on evaluation seeds 0–4 and on
#      fresh seeds 5–9, and the pictures.
# About 13 minutes of training on 2 cores alone (694–840 s measured: docs/running.md).
# Everything goes to runs/main-seed$SEED/{bc,dpail}.
# Running it again resumes an unfinished run; FRESH=1 starts over.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bin dpail
dpail=target/release/dpail
seed=${SEED:-0}
config=configs/maze2d-medium-quick.toml
# The start's length is the config's warm start, so the recipe has one place for it.
bc_steps=$(sed -n 's/^warm_start_steps *= *\([0-9]*\).*/\1/p' "$config")
[ -n "$bc_steps" ] || { echo "[main] $config has no learner.warm_start_steps" >&2; exit 1; }
iterations=40
root=runs/main-seed$seed
[ -n "${FRESH:-}" ] && rm -rf "$root"
mkdir -p "$root"
seeds=(--set "learner.seed=$seed" --set "demos.seed=$seed")
start=$(date +%s)

if ! grep -q "\"step\":$bc_steps," "$root/bc/metrics.jsonl" 2>/dev/null; then
  resume=()
  [ -d "$root/bc/checkpoints" ] && resume=(--resume) && echo "[main] resuming $root/bc"
  "$dpail" bc --config "$config" --run-dir "$root/bc" --steps $bc_steps --save-every 1000 \
    "${seeds[@]}" "${resume[@]}"
fi
if ! grep -q '"completed": true' "$root/dpail/summary.json" 2>/dev/null; then
  if [ -d "$root/dpail/checkpoints" ]; then
    echo "[main] resuming $root/dpail"
    "$dpail" train --resume --run-dir "$root/dpail" --actors 2 --listen 127.0.0.1:0
  else
    "$dpail" train --config "$config" --run-dir "$root/dpail" --actors 2 --listen 127.0.0.1:0 \
      --set "learner.init_policy=$root/bc/policy.safetensors" --set learner.warm_start_steps=0 \
      --set learner.iterations=$iterations --set eval.every=0 "${seeds[@]}"
  fi
fi
trained=$(($(date +%s) - start))
for run in "$root/bc" "$root/dpail"; do
  for first in 0 5; do
    [ -f "$run/eval-s$first.json" ] || "$dpail" eval --run "$run" --episodes 50 --seeds 5 \
      --seed $first --out "$run/eval-s$first.json" >/dev/null
  done
  "$dpail" plot "$run" >/dev/null
done
python3 - "$root" "$seed" "$trained" <<'PY'
import json, sys
root, seed, trained = sys.argv[1], sys.argv[2], int(sys.argv[3])
def line(run, first):
    e = json.load(open(f"{root}/{run}/eval-s{first}.json"))
    f = lambda k: f"{e[k]['mean']:.3f} ± {e[k]['stderr']:.3f}"
    return f"score {f('score')}, mode entropy {f('entropy')}, MMD {f('mmd')}"
print(f"[main] maze2d-medium, training seed {seed}; the paper's evaluation, 5 seeds × 50 episodes:")
for run, name in (("dpail", "DPAIL       "), ("bc", "its BC start")):
    print(f"[main]   {name} fresh seeds 5–9: {line(run, 5)}")
    print(f"[main]   {name} seeds 0–4:       {line(run, 0)}")
print(f"[main] paper (Table 1): DPAIL 0.99 / 0.91, Diffusion-BC 0.93 / 0.93 (score / entropy)")
print(f"[main] this run's steps took {trained} s (resumed runs count only this invocation)")
print(f"[main] pictures: {root}/dpail/trajectories.png, {root}/dpail/learning_curves.png")
PY
