#!/usr/bin/env bash
# Latent-conditioned DPAIL (the paper's section 4 and appendix F, issue 23) on the mazes, with
# the quick configs and the main job's recipe: per task and training seed, a latent-conditioned
# Diffusion-BC start (`dpail bc --set model.latent_codes=K`: the posterior q(z | window) trained
# by its mutual-information term beside the BC loss), then DPAIL from it (`dpail train`,
# learner + 2 actors drawing one code per episode from the uniform prior), each policy
# evaluated as the paper does (5 seeds × 50 episodes, codes drawn per episode) on evaluation
# seeds 0–4 and fresh seeds 5–9, then each code alone (`dpail eval --latent z`) on seeds 5–9,
# and drawn (`dpail plot`: RUN/latent_codes.png, a panel per code).
#
# Resumable: each step is skipped when its output exists, and an unfinished run continues from
# its checkpoint. One CPU-heavy job at a time.
#
#   scripts/latent.sh                               # maze2d-medium, K = 3, training seed 0
#   TASKS=maze2d-large CODES=5 BC_STEPS=24000 scripts/latent.sh
#   SEEDS="0 1" scripts/latent.sh
#   LABEL=ep SET=dpail.latent_posterior=episode scripts/latent.sh   # codes per demonstration
#   scripts/latent.sh table                         # the results so far (markdown)
set -euo pipefail
cd "$(dirname "$0")/.."
DPAIL=${DPAIL:-target/release/dpail}
ROOT=${ROOT:-runs/latent}
TASKS=${TASKS:-maze2d-medium}
SEEDS=${SEEDS:-0}
CODES=${CODES:-3}              # K; the mazes' goals: 3 (medium), 5 (large)
BC_STEPS=${BC_STEPS:-24000}
ITERATIONS=${ITERATIONS:-40}
EPISODES=${EPISODES:-50}
SET=${SET:-}                   # space-separated SECTION.KEY=VALUE overrides for both runs
LABEL=${LABEL:-}               # a name for SET's variant in the run folders' names
mkdir -p "$ROOT"

log() { echo "[latent $(date -u +%H:%M:%S)] $*" >&2; }
source scripts/lib/recipe.sh

# The paper's evaluation of a run folder's policy on seeds 0–4 and 5–9 (codes from the prior;
# seeds 0–4 last, so that its episodes are the ones drawn), each code alone on seeds 5–9, then
# the pictures.
evaluate() {
  local run=$1 z
  for z in $(seq 0 $((CODES - 1))); do
    [ -f "$run/code$z/eval-s5.json" ] && continue
    mkdir -p "$run/code$z"
    log "evaluating $run, code $z alone, on seeds 5–9"
    "$DPAIL" eval --run "$run" --latent "$z" --episodes "$EPISODES" --seeds 5 --seed 5 \
      --out "$run/code$z/eval-s5.json" >/dev/null
  done
  for first in 5 0; do
    [ -f "$run/eval-s$first.json" ] && continue
    log "evaluating $run on seeds $first–$((first + 4)), codes from the prior"
    "$DPAIL" eval --run "$run" --episodes "$EPISODES" --seeds 5 --seed $first \
      --out "$run/eval-s$first.json" >/dev/null
  done
  "$DPAIL" plot "$run" >/dev/null
}

table() {
  python3 - "$ROOT" <<'EOF'
import json, os, sys
root = sys.argv[1]
def load(*p):
    p = os.path.join(root, *p)
    return json.load(open(p)) if os.path.exists(p) else None
def cell(d):
    if d is None:
        return "–"
    return f"{d['score']['mean']:.3f} ± {d['score']['stderr']:.3f} / {d['entropy']['mean']:.2f}"
runs = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
print("| run | seeds 0–4: score / entropy | seeds 5–9: score / entropy | goals per code, prior draws (seeds 5–9) | each code alone, seeds 5–9: success, goals |")
print("|---|---|---|---|---|")
for r in runs:
    fresh = load(r, "eval-s5.json")
    per = ""
    if fresh and fresh.get("latent"):
        per = "; ".join(f"z{c['code']}: {c['mode_counts']}" for c in fresh["latent"]["per_code"])
    alone = []
    z = 0
    while (d := load(r, f"code{z}", "eval-s5.json")) is not None:
        counts = [sum(s["mode_counts"][g] for s in d["per_seed"]) for g in range(len(d["per_seed"][0]["mode_counts"]))]
        alone.append(f"z{z}: {d['score']['mean']:.2f}, {counts}")
        z += 1
    print(f"| {r} | {cell(load(r, 'eval-s0.json'))} | {cell(fresh)} | {per} | {'; '.join(alone)} |")
EOF
}

if [ "${1:-}" = table ]; then table; exit 0; fi
[ -x "$DPAIL" ] || { echo "build first: cargo build --release --locked --bin dpail" >&2; exit 1; }

for task in $TASKS; do
  config=configs/$task-quick.toml
  [ -f "$config" ] || { echo "no $config" >&2; exit 1; }
  both=(--set "model.latent_codes=$CODES")
  for kv in $SET; do both+=(--set "$kv"); done
  for seed in $SEEDS; do
    seeds=(--set "learner.seed=$seed" --set "demos.seed=$seed" --set "dpail.seed=$seed")
    name=$task-k$CODES${LABEL:+-$LABEL}
    bc="$ROOT/$name-bc-s$seed"
    bc_start "$bc" "$BC_STEPS" "$task seed $seed: latent Diffusion-BC start, K = $CODES, $BC_STEPS steps" \
      --config "$config" "${seeds[@]}" "${both[@]}"
    evaluate "$bc"
    run="$ROOT/$name-dpail-s$seed"
    dpail_from "$run" "$bc" "$ITERATIONS" "$task seed $seed: latent DPAIL, $ITERATIONS iterations from $bc" \
      --config "$config" --set eval.every=0 "${seeds[@]}" "${both[@]}"
    evaluate "$run"
  done
done
table
