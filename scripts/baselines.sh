#!/usr/bin/env bash
# The BC baseline (issue 22): per task and training seed, a Gaussian MLP policy fitted to the
# expert's (state, action) pairs by maximum likelihood (`dpail bc --set learner.method=bc`),
# saved after each of STAGES steps; every stage × temperature is evaluated as the paper does
# (5 seeds × 50 episodes) on evaluation seeds 0–4, the best one is chosen there and evaluated on
# fresh seeds 5–9.
#
# Resumable: each step is skipped when its output exists, and an unfinished run continues from
# its checkpoint.
#
#   scripts/baselines.sh                       # both mazes, training seeds 0 1 2, into runs/baselines
#   TASKS=maze2d-medium SEEDS=0 scripts/baselines.sh
#   scripts/baselines.sh table                 # the results so far (markdown, from eval files)
set -euo pipefail
cd "$(dirname "$0")/.."
DPAIL=${DPAIL:-target/release/dpail}
ROOT=${ROOT:-runs/baselines}
TASKS=${TASKS:-maze2d-medium maze2d-large}
SEEDS=${SEEDS:-0 1 2}
STAGES=${STAGES:-10000 20000 40000 80000}
TEMPERATURES=${TEMPERATURES:-0 0.5 1}
EPISODES=${EPISODES:-50}
mkdir -p "$ROOT"

log() { echo "[baselines $(date -u +%H:%M:%S)] $*" >&2; }

table() {
  python3 - "$ROOT" <<'PY'
import json, os, sys
root = sys.argv[1]
def cell(p):
    if not os.path.exists(p):
        return "–"
    d = json.load(open(p))
    return f"{d['score']['mean']:.3f} ± {d['score']['stderr']:.3f} / {d['entropy']['mean']:.2f}"
print("| run | chosen (steps, temperature) | seeds 0–4: score / entropy | seeds 5–9: score / entropy | wall-clock |")
print("|---|---|---|---|---|")
for r in sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d))):
    c = os.path.join(root, r, "chosen.json")
    if not os.path.exists(c):
        continue
    ch = json.load(open(c))
    print(f"| {r} | {ch['steps']}, {ch['temperature']} | {cell(os.path.join(root, r, 'chosen', 'eval-s0.json'))} "
          f"| {cell(os.path.join(root, r, 'chosen', 'eval-s5.json'))} | {ch['wall_s']:.0f} s |")
PY
}

if [ "${1:-}" = table ]; then table; exit 0; fi
[ -x "$DPAIL" ] || { echo "build first: cargo build --release --locked --bin dpail" >&2; exit 1; }

for task in $TASKS; do
  config=configs/$task-quick.toml
  [ -f "$config" ] || { echo "no $config" >&2; exit 1; }
  for seed in $SEEDS; do
    run="$ROOT/$task-bc-s$seed"
    mkdir -p "$run/stages" "$run/select" "$run/chosen"
    for steps in $STAGES; do
      stage="$run/stages/policy-$steps.safetensors"
      if [ ! -f "$stage" ]; then
        log "$task seed $seed: BC to $steps steps"
        resume=()
        [ -d "$run/checkpoints" ] && resume=(--resume)
        "$DPAIL" bc --config "$config" --run-dir "$run" --steps "$steps" --save-every 2000 \
          --set learner.method=bc --set "learner.seed=$seed" --set "demos.seed=$seed" \
          "${resume[@]}" >/dev/null
        cp "$run/policy.safetensors" "$stage.tmp" && mv "$stage.tmp" "$stage"
      fi
      for t in $TEMPERATURES; do
        out="$run/select/$steps-t$t.json"
        [ -f "$out" ] && continue
        log "$task seed $seed: evaluating $steps steps at temperature $t on seeds 0–4"
        "$DPAIL" eval --run "$run" --checkpoint "$stage" --set "actor.temperature=$t" \
          --episodes "$EPISODES" --seeds 5 --seed 0 --out "$out" >/dev/null
      done
    done
    # The stage and temperature that score best on seeds 0–4 (ties: the higher entropy), then
    # their evaluation on fresh seeds 5–9.
    read -r steps t < <(python3 - "$run" <<'PY'
import json, os, sys
run = sys.argv[1]
sel = os.path.join(run, "select")
rows = []
for f in sorted(os.listdir(sel)):
    # (eval also writes eval_trajectories.json beside its output)
    if not (f.endswith(".json") and "-t" in f):
        continue
    d = json.load(open(os.path.join(sel, f)))
    steps, t = f[:-5].split("-t")
    rows.append((d["score"]["mean"], d["entropy"]["mean"], int(steps), t))
score, entropy, steps, t = max(rows)
metrics = [json.loads(l) for l in open(os.path.join(run, "metrics.jsonl"))]
wall = next(m["wall_s"] for m in metrics if m["step"] == steps)
tmp = os.path.join(run, "chosen.json.tmp")
json.dump({"steps": steps, "temperature": float(t), "wall_s": wall,
           "screen": {f"{r[2]}-t{r[3]}": r[0] for r in rows}}, open(tmp, "w"), indent=1)
os.replace(tmp, os.path.join(run, "chosen.json"))
print(steps, t)
PY
)
    fresh="$run/fresh/$steps-t$t.json"
    if [ ! -f "$fresh" ]; then
      log "$task seed $seed: the chosen policy ($steps steps, temperature $t) on seeds 5–9"
      mkdir -p "$run/fresh"
      "$DPAIL" eval --run "$run" --checkpoint "$run/stages/policy-$steps.safetensors" \
        --set "actor.temperature=$t" --episodes "$EPISODES" --seeds 5 --seed 5 \
        --out "$fresh" >/dev/null
      mv "$run/fresh/eval_trajectories.json" "${fresh%.json}.trajectories.json"
    fi
    cp "$run/select/$steps-t$t.json" "$run/chosen/eval-s0.json"
    cp "$fresh" "$run/chosen/eval-s5.json"
    # The pictures: the chosen policy's episodes of fresh seed 5 beside the expert's.
    cp "${fresh%.json}.trajectories.json" "$run/eval_trajectories.json"
    "$DPAIL" plot "$run" >/dev/null
  done
done
table
