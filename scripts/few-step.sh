#!/usr/bin/env bash
# Few-step sampling on N = 50 policies (issue 23): per training seed, the main job's
# maze2d-medium recipe at the full config's N = 50 (`--set model.steps=50`: a 24 000-step
# Diffusion-BC start, then 40 DPAIL iterations with DDPM actors), then both policies evaluated
# with each sampler (K = 0: the DDPM sampler over all 50 steps; K = 20, 10, 5: the DDIM-style
# sampler, η = 1, the setting chosen on seeds 0–4 of the N = 20 policies) on the same
# EVAL_SEEDS evaluation seeds from 5 on, 50 episodes a seed. Nothing is chosen on these seeds.
# A seed fixes the episodes' start states, so the table pairs each sampler's score with the
# DDPM sampler's seed by seed: the difference's standard error is that of the per-seed
# differences.
#
# Resumable: each step is skipped when its output exists, and an unfinished run continues from
# its checkpoint. One CPU-heavy job at a time.
#
#   scripts/few-step.sh                  # training seed 0, 20 evaluation seeds (1000 episodes)
#   SEEDS="0 1" scripts/few-step.sh
#   scripts/few-step.sh table            # the results so far (markdown)
set -euo pipefail
cd "$(dirname "$0")/.."
DPAIL=${DPAIL:-target/release/dpail}
ROOT=${ROOT:-runs/few-step}
SEEDS=${SEEDS:-0}
BC_STEPS=${BC_STEPS:-24000}
ITERATIONS=${ITERATIONS:-40}
EVAL_SEEDS=${EVAL_SEEDS:-20}
SAMPLERS=${SAMPLERS:-0 20 10 5}   # K; 0 = DDPM over all N steps
CONFIG=configs/maze2d-medium-quick.toml
mkdir -p "$ROOT"

log() { echo "[few-step $(date -u +%H:%M:%S)] $*" >&2; }
source scripts/lib/recipe.sh

table() {
  python3 - "$ROOT" $SAMPLERS <<'EOF'
import json, math, os, sys
root, samplers = sys.argv[1], [int(k) for k in sys.argv[2:]]
def load(run, k):
    p = os.path.join(root, run, f"eval-k{k}.json")
    return json.load(open(p)) if os.path.exists(p) else None
def mean_se(xs):
    m = sum(xs) / len(xs)
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs))
pooled = {k: [] for k in samplers if k != 0}
print("| policy | sampler | score / entropy / MMD | minus DDPM's, paired by seed | eval time |")
print("|---|---|---|---|---|")
for run in sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d))):
    base = load(run, 0)
    for k in samplers:
        d = load(run, k)
        if d is None:
            continue
        diff = "–"
        if base is not None and k != 0:
            a = {s["seed"]: s["score"] for s in base["per_seed"]}
            ds = [s["score"] - a[s["seed"]] for s in d["per_seed"] if s["seed"] in a]
            pooled[k] += ds
            diff = "{:+.3f} ± {:.3f}".format(*mean_se(ds))
        name = "DDPM, 50 steps" if k == 0 else f"K = {k}, η = 1"
        t = d.get("wall_s")
        print(f"| {run} | {name} | {d['score']['mean']:.3f} ± {d['score']['stderr']:.3f} / "
              f"{d['entropy']['mean']:.2f} / {d['mmd']['mean']:.3f} | {diff} | "
              f"{'' if t is None else f'{t:.0f} s'} |")
for k, ds in pooled.items():
    if len(ds) > 1:
        print(f"| every policy above, pooled ({len(ds)} policy-seeds) | K = {k}, η = 1 | | "
              "{:+.3f} ± {:.3f} | |".format(*mean_se(ds)))
EOF
}

if [ "${1:-}" = table ]; then table; exit 0; fi
[ -x "$DPAIL" ] || { echo "build first: cargo build --release --locked --bin dpail" >&2; exit 1; }

evaluate() {
  local run=$1 k t0
  for k in $SAMPLERS; do
    [ -f "$run/eval-k$k.json" ] && continue
    log "evaluating $run at K = $k on seeds 5–$((4 + EVAL_SEEDS))"
    t0=$(date +%s)
    "$DPAIL" eval --run "$run" --episodes 50 --seeds "$EVAL_SEEDS" --seed 5 \
      --set "actor.sample_steps=$k" --out "$run/eval-k$k.json.part" >/dev/null
    # The evaluation's wall-clock goes into its file, beside what `dpail eval` wrote.
    python3 - "$run/eval-k$k.json.part" "$(($(date +%s) - t0))" <<'EOF'
import json, sys
d = json.load(open(sys.argv[1])); d["wall_s"] = float(sys.argv[2])
json.dump(d, open(sys.argv[1], "w"))
EOF
    mv "$run/eval-k$k.json.part" "$run/eval-k$k.json"
  done
}

for seed in $SEEDS; do
  seeds=(--set "learner.seed=$seed" --set "demos.seed=$seed" --set model.steps=50)
  bc="$ROOT/maze2d-medium-n50-bc-s$seed"
  bc_start "$bc" "$BC_STEPS" "seed $seed: Diffusion-BC start, N = 50, $BC_STEPS steps" \
    --config "$CONFIG" "${seeds[@]}"
  evaluate "$bc"
  run="$ROOT/maze2d-medium-n50-dpail-s$seed"
  dpail_from "$run" "$bc" "$ITERATIONS" "seed $seed: DPAIL, $ITERATIONS iterations from $bc, DDPM actors" \
    --config "$CONFIG" --set eval.every=0 "${seeds[@]}"
  evaluate "$run"
done
table
