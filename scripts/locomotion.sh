#!/usr/bin/env bash
# DPAIL and Diffusion-BC on the locomotion tasks (issue 17), with the quick configs: per task and
# training seed, one Diffusion-BC start (`dpail bc`), then DPAIL from it (`dpail train`, learner
# + 2 actors), each policy evaluated as the paper does (5 seeds × 50 episodes) on evaluation
# seeds 0–4 and on fresh seeds 5–9, and drawn (`dpail plot`).
#
# Resumable: each step is skipped when its output exists, and an unfinished run continues from
# its checkpoint, so the same command picks up where a stopped one ended. One CPU-heavy job at a
# time (the 2 actors and the learner share the cores).
#
#   scripts/locomotion.sh                          # every task, training seed 0, into runs/locomotion
#   TASKS="halfcheetah" SEEDS="0 1" scripts/locomotion.sh
#   BC_STEPS=16000 ITERATIONS=10 scripts/locomotion.sh   # the defaults
#   scripts/locomotion.sh table                    # the results so far (markdown, from eval files)
#   TASKS=ant DATASET=ant-authors.safetensors LABEL=authors scripts/locomotion.sh
#                                                  # another dataset (e.g. `dpail demos import` of the
#                                                  # authors' buffers), runs named ant-authors-bc-s0, …
#   BC_LABEL=48k BC_STEPS=48000 scripts/locomotion.sh   # a longer start, runs named halfcheetah-bc48k-s0
#   DPAIL_LABEL=kg DPAIL_SET="dpail.generated_median_arg=2" scripts/locomotion.sh
#                                                  # DPAIL with other settings, runs named …-dpail-kg-s0
#   LABEL=e1 SET="actor.execute=1" scripts/locomotion.sh
#                                                  # overrides for both the start and DPAIL (here the
#                                                  # sampler: replan after every action), runs named
#                                                  # halfcheetah-e1-bc-s0, …
#   SELECT=1 scripts/locomotion.sh                 # keep every iteration's θ_old, choose the iteration
#                                                  # on seeds 0–4 (SELECT_EPISODES per seed, the start
#                                                  # included), evaluate it in full: RUN/chosen/
set -euo pipefail
cd "$(dirname "$0")/.."
DPAIL=${DPAIL:-target/release/dpail}
ROOT=${ROOT:-runs/locomotion}
TASKS=${TASKS:-halfcheetah walker2d ant antgoal}
SEEDS=${SEEDS:-0}
BC_STEPS=${BC_STEPS:-16000}
ITERATIONS=${ITERATIONS:-10}
EPISODES=${EPISODES:-50}
DATASET=${DATASET:-}   # empty: the config's learner.dataset
LABEL=${LABEL:-}       # a name part for runs on another dataset
BC_LABEL=${BC_LABEL:-}         # a name part for the Diffusion-BC start (e.g. its length)
DPAIL_LABEL=${DPAIL_LABEL:-}   # a name part for DPAIL runs with DPAIL_SET
DPAIL_SET=${DPAIL_SET:-}       # space-separated SECTION.KEY=VALUE overrides for the DPAIL runs
SET=${SET:-}                   # the same, for the start and the DPAIL runs (and so their evaluations)
SELECT=${SELECT:-}             # 1: choose the DPAIL iteration on seeds 0–4
SELECT_EPISODES=${SELECT_EPISODES:-10}
mkdir -p "$ROOT"

log() { echo "[locomotion $(date -u +%H:%M:%S)] $*" >&2; }

# The paper's evaluation of a run folder's policy on seeds 5–9 and 0–4, then its pictures
# (`dpail plot` draws the episodes of the last evaluation's first seed: seed 0).
evaluate() {
  local run=$1
  for first in 5 0; do
    [ -f "$run/eval-s$first.json" ] && continue
    log "evaluating $run on seeds $first–$((first + 4))"
    "$DPAIL" eval --run "$run" --episodes "$EPISODES" --seeds 5 --seed $first \
      --out "$run/eval-s$first.json" >/dev/null
  done
  "$DPAIL" plot "$run" >/dev/null
}

# The iteration of a DPAIL run (its θ_old after that iteration, or the start it began from)
# that scores best on evaluation seeds 0–4 with SELECT_EPISODES episodes each, then that
# policy's full evaluation on seeds 0–4 and fresh seeds 5–9 (RUN/chosen/eval-s*.json). Only
# seeds 0–4 decide, so seeds 5–9 stay fresh for the chosen policy.
choose() {
  local run=$1 start=$2 ck name
  mkdir -p "$run/select"
  for ck in "$start/policy.safetensors" "$run"/checkpoints/iter-*.ckpt; do
    name=$(basename "$ck" .ckpt)
    [ "$ck" = "$start/policy.safetensors" ] && name=start
    [ -f "$run/select/$name.json" ] && continue
    log "choosing: $run $name on seeds 0–4 ($SELECT_EPISODES episodes each)"
    "$DPAIL" eval --run "$run" --checkpoint "$ck" --episodes "$SELECT_EPISODES" --seeds 5 --seed 0 \
      --out "$run/select/$name.json" >/dev/null
  done
  ck=$(python3 - "$run" "$start/policy.safetensors" <<'EOF'
import json, os, sys
run, start = sys.argv[1], sys.argv[2]
sel = os.path.join(run, "select")
scores = {f[:-5]: json.load(open(os.path.join(sel, f)))["score"]["mean"]
          for f in sorted(os.listdir(sel)) if f == "start.json" or f.startswith("iter-")}
best = max(scores, key=scores.get)
path = start if best == "start" else os.path.join(run, "checkpoints", best + ".ckpt")
tmp = os.path.join(run, "chosen.json.tmp")
json.dump({"chosen": best, "checkpoint": path, "scores_seeds_0_4": scores}, open(tmp, "w"), indent=1)
os.replace(tmp, os.path.join(run, "chosen.json"))
print(path)
EOF
)
  # The start's and the last iteration's policies were evaluated already (same weights, same
  # seeds: the same figures).
  local same=
  [ "$ck" = "$start/policy.safetensors" ] && same=$start
  [ "$ck" = "$run/checkpoints/iter-$(printf %06d "$ITERATIONS").ckpt" ] && same=$run
  mkdir -p "$run/chosen"
  for first in 0 5; do
    [ -f "$run/chosen/eval-s$first.json" ] && continue
    if [ -n "$same" ]; then cp "$same/eval-s$first.json" "$run/chosen/eval-s$first.json"; continue; fi
    log "evaluating $run's chosen policy ($ck) on seeds $first–$((first + 4))"
    "$DPAIL" eval --run "$run" --checkpoint "$ck" --episodes "$EPISODES" --seeds 5 --seed $first \
      --out "$run/chosen/eval-s$first.json" >/dev/null
  done
}

table() {
  python3 - "$ROOT" <<'EOF'
import json, os, sys
root = sys.argv[1]
def cell(run, s, sub=""):
    p = os.path.join(root, run, sub, f"eval-s{s}.json")
    if not os.path.exists(p):
        return "–"
    d = json.load(open(p))
    return f"{d['score']['mean']:.3f} ± {d['score']['stderr']:.3f} / {d['entropy']['mean']:.2f}"
runs = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
print("| run | seeds 0–4: score / entropy | seeds 5–9: score / entropy |")
print("|---|---|---|")
for r in runs:
    print(f"| {r} | {cell(r, 0)} | {cell(r, 5)} |")
    c = os.path.join(root, r, "chosen.json")
    if os.path.exists(c):
        chosen = json.load(open(c))["chosen"]
        print(f"| {r}, chosen: {chosen} | {cell(r, 0, 'chosen')} | {cell(r, 5, 'chosen')} |")
EOF
}

if [ "${1:-}" = table ]; then table; exit 0; fi
[ -x "$DPAIL" ] || { echo "build first: cargo build --release --locked --bin dpail" >&2; exit 1; }

for task in $TASKS; do
  config=configs/$task-quick.toml
  [ -f "$config" ] || { echo "no $config" >&2; exit 1; }
  name=$task${LABEL:+-$LABEL}
  # Overrides of both runs: the dataset and SET.
  both=()
  [ -n "$DATASET" ] && both=(--set "learner.dataset=$DATASET")
  for kv in $SET; do both+=(--set "$kv"); done
  for seed in $SEEDS; do
    bc="$ROOT/$name-bc$BC_LABEL-s$seed"
    if [ ! -f "$bc/policy.safetensors" ] || ! grep -q "\"step\":$BC_STEPS," "$bc/metrics.jsonl" 2>/dev/null; then
      log "$task seed $seed: Diffusion-BC start, $BC_STEPS steps"
      resume=()
      [ -d "$bc/checkpoints" ] && resume=(--resume)
      "$DPAIL" bc --config "$config" --run-dir "$bc" --steps "$BC_STEPS" --save-every 1000 \
        --set "learner.seed=$seed" --set "demos.seed=$seed" --set "dpail.seed=$seed" \
        "${both[@]}" "${resume[@]}" >/dev/null
    fi
    evaluate "$bc"
    run="$ROOT/$name-dpail${BC_LABEL:+-from$BC_LABEL}${DPAIL_LABEL:+-$DPAIL_LABEL}-s$seed"
    extra=()
    for kv in $DPAIL_SET; do extra+=(--set "$kv"); done
    if [ -n "$SELECT" ]; then
      extra+=(--set learner.checkpoint_every=1 --set "learner.keep_checkpoints=$ITERATIONS")
    fi
    if [ ! -f "$run/summary.json" ] || ! grep -q '"completed": true' "$run/summary.json"; then
      log "$task seed $seed: DPAIL, $ITERATIONS iterations from $bc"
      if [ -d "$run/checkpoints" ]; then
        "$DPAIL" train --resume --run-dir "$run" --actors 2 --listen 127.0.0.1:0 --quiet >/dev/null
      else
        "$DPAIL" train --config "$config" --run-dir "$run" --actors 2 --listen 127.0.0.1:0 --quiet \
          --set "learner.init_policy=$bc/policy.safetensors" --set learner.warm_start_steps=0 \
          --set "learner.iterations=$ITERATIONS" --set "learner.seed=$seed" \
          --set "demos.seed=$seed" --set "dpail.seed=$seed" "${both[@]}" "${extra[@]}" >/dev/null
      fi
    fi
    evaluate "$run"
    if [ -n "$SELECT" ]; then choose "$run" "$bc"; fi
  done
done
table
