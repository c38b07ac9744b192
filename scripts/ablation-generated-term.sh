#!/usr/bin/env bash
# What DPAIL's generated-window term contributes (issue 24), on maze2d-medium with the recipe of
# docs/results-maze2d.md: per training seed, one 24 000-step EMA Diffusion-BC start, then from it
# 40 DPAIL iterations (learner + 2 actors, actors at temperature 0.5) with each variant of the
# generated term, and as the control Diffusion-BC continued for about the same wall-clock. Every
# policy is evaluated as the paper does (5 seeds × 50 episodes) on seeds 0–4 and on fresh
# seeds 5–9.
#
# Resumable: each step is skipped when its output exists, and an unfinished run continues from
# its checkpoint, so the same command picks up where a stopped one ended. One CPU-heavy job at a
# time (the 2 actors and the learner share the cores).
#
#   scripts/ablation-generated-term.sh            # seeds 0 1 2 3, into runs/ablation-24
#   SEEDS="0 1" ROOT=/tmp/abl scripts/ablation-generated-term.sh
#   ONLY="kappa-g-auto bc-more-auto" SEEDS="4 5" scripts/ablation-generated-term.sh   # the two recipes
#   scripts/ablation-generated-term.sh table      # the table so far (markdown, from eval files)
#   scripts/ablation-generated-term.sh terms      # where each run's terms sat (from metrics.jsonl)
set -euo pipefail
cd "$(dirname "$0")/.."
DPAIL=${DPAIL:-target/release/dpail}
ROOT=${ROOT:-runs/ablation-24}
SEEDS=${SEEDS:-0 1 2 3}
CONFIG=configs/maze2d-medium-quick.toml
BC_STEPS=${BC_STEPS:-24000}
ITERATIONS=${ITERATIONS:-40}
# The control's extra BC steps: the wall-clock of seed 0's clip run alone on the 2 cores
# (374 s) at seed 0's BC rate (13.0 steps/s), rounded to 1000. A fixed count, because a run's
# wall-clock depends on what else shares the machine.
BC_MORE_STEPS=${BC_MORE_STEPS:-5000}
TEMPERATURE=0.5
# The variants: a name and its overrides. `kappa-g` is added per seed from the clip run's
# instrumented arguments (below), so it must come after `clip`.
# Every variant but kappa-g-auto holds κ_G fixed (the config sets it moving).
FIXED=dpail.generated_median_arg=0
VARIANTS=(
  "clip|dpail.generated_old_error={kind=\"clip\",max=0.2} $FIXED"
  "zero|dpail.generated_old_error={kind=\"zero\"} $FIXED"
  "raw|dpail.generated_old_error={kind=\"raw\"} $FIXED"
  "off|dpail.generated_term=false $FIXED"
)
mkdir -p "$ROOT"

log() { echo "[ablation $(date -u +%H:%M:%S)] $*" >&2; }

# The paper's evaluation of a run folder (its policy or its BC policy) on seeds 0–4 and 5–9.
evaluate() {
  local run=$1
  [ -f "$run/eval-s0.json" ] || "$DPAIL" eval --run "$run" --episodes "${EPISODES:-50}" --seeds 5 --seed 0 \
    --set actor.temperature=$TEMPERATURE --out "$run/eval-s0.json" >/dev/null
  [ -f "$run/eval-s5.json" ] || "$DPAIL" eval --run "$run" --episodes "${EPISODES:-50}" --seeds 5 --seed 5 \
    --set actor.temperature=$TEMPERATURE --out "$run/eval-s5.json" >/dev/null
}

# The kappa of the generated term alone at which the clip run's median sigmoid argument would be
# about 2: κ_G = κ · 2 / (mean over iterations of the median argument).
kappa_g() {
  python3 - "$1/metrics.jsonl" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if '"arg_generated"' in l]
med = [r["arg_generated"][1] for r in rows if r.get("arg_generated")]
m = sum(med) / len(med)
print(f"{100.0 * 2.0 / max(m, 1e-6):.6g}")
EOF
}

# ONLY: the variants to run (names as in the table; the start and bc-more always run).
ONLY=${ONLY:-}
dpail_run() {
  local seed=$1 name=$2 sets=$3 start=$4
  local run="$ROOT/s$seed-$name"
  if [ -n "$ONLY" ] && [[ " $ONLY " != *" $name "* ]]; then return 0; fi
  if [ ! -f "$run/summary.json" ] || ! grep -q '"completed": true' "$run/summary.json"; then
    local args=(--set "learner.init_policy=$start" --set learner.warm_start_steps=0
      --set learner.iterations=$ITERATIONS --set actor.temperature=$TEMPERATURE
      --set eval.every=0 --set "learner.seed=$seed" --set "demos.seed=$seed")
    for s in $sets; do args+=(--set "$s"); done
    log "seed $seed: DPAIL, $name ($sets)"
    if [ -d "$run/checkpoints" ]; then
      "$DPAIL" train --resume --run-dir "$run" --actors 2 --listen 127.0.0.1:0 --quiet >/dev/null
    else
      "$DPAIL" train --config $CONFIG --run-dir "$run" --actors 2 --listen 127.0.0.1:0 --quiet \
        "${args[@]}" >/dev/null
    fi
  fi
  evaluate "$run"
}

table() {
  python3 - "$ROOT" <<'EOF'
import json, os, statistics, sys
root = sys.argv[1]
def score(run, s):
    p = os.path.join(root, run, f"eval-s{s}.json")
    return json.load(open(p))["score"]["mean"] if os.path.exists(p) else None
seeds = sorted({d.split("-")[0] for d in os.listdir(root) if d.startswith("s")})
names = ["bc", "clip", "zero", "raw", "off", "kappa-g", "kappa-g-auto", "bc-more", "bc-more-auto", "bc-more-40k"]
print("| variant | " + " | ".join(f"{s} (0–4 / 5–9)" for s in seeds) + " | mean change vs start, 0–4 / 5–9 |")
print("|---" * (len(seeds) + 2) + "|")
for n in names:
    cells, d0, d5 = [], [], []
    for s in seeds:
        a, b = score(f"{s}-{n}", 0), score(f"{s}-{n}", 5)
        sa, sb = score(f"{s}-bc", 0), score(f"{s}-bc", 5)
        cells.append("–" if a is None else f"{a:.3f} / {b:.3f}" if b is not None else f"{a:.3f} / –")
        if n != "bc" and None not in (a, b, sa, sb):
            d0.append(a - sa); d5.append(b - sb)
    ch = f"{statistics.mean(d0):+.3f} / {statistics.mean(d5):+.3f}" if d0 else "–"
    print(f"| {n} | " + " | ".join(cells) + f" | {ch} |")
EOF
}

# Where the terms sit, per run: means over its iterations of the generated term's median
# sigmoid argument, its saturated fraction and both terms' gradient norms.
terms() {
  python3 - "$ROOT" <<'EOF'
import json, os, statistics, sys
root = sys.argv[1]
print("| run | median argument, generated | saturated generated | ‖g‖ expert | ‖g‖ generated |")
print("|---|---|---|---|---|")
for run in sorted(os.listdir(root)):
    p = os.path.join(root, run, "metrics.jsonl")
    if "bc" in run or not os.path.exists(p):
        continue
    rows = [json.loads(l) for l in open(p)]
    rows = [r for r in rows if "grad_norm_expert" in r]
    if not rows:
        continue
    m = lambda f: statistics.mean(f(r) for r in rows)
    med = m(lambda r: (r.get("arg_generated") or [0, 0, 0])[1])
    print(f"| {run} | {med:.2f} | {m(lambda r: r.get('saturated_generated') or 0):.2f} "
          f"| {m(lambda r: r['grad_norm_expert']):.1f} | {m(lambda r: r['grad_norm_generated']):.1f} |")
EOF
}

if [ "${1:-}" = table ]; then table; exit 0; fi
if [ "${1:-}" = terms ]; then terms; exit 0; fi
[ -x "$DPAIL" ] || { echo "build first: cargo build --release --locked --bin dpail" >&2; exit 1; }

for seed in $SEEDS; do
  bc="$ROOT/s$seed-bc"
  if [ ! -f "$bc/policy.safetensors" ] || ! grep -q "\"step\":$BC_STEPS," "$bc/metrics.jsonl" 2>/dev/null; then
    log "seed $seed: Diffusion-BC start, $BC_STEPS steps"
    resume=()
    [ -d "$bc/checkpoints" ] && resume=(--resume)
    "$DPAIL" bc --config $CONFIG --run-dir "$bc" --steps $BC_STEPS --save-every 1000 \
      --set "learner.seed=$seed" --set "demos.seed=$seed" "${resume[@]}" >/dev/null
  fi
  evaluate "$bc"
  start="$bc/policy.safetensors"
  for v in "${VARIANTS[@]}"; do
    dpail_run "$seed" "${v%%|*}" "${v#*|}" "$start"
  done
  if [ -z "$ONLY" ] || [[ " $ONLY " == *" kappa-g "* ]]; then
    dpail_run "$seed" kappa-g "dpail.generated_kappa=$(kappa_g "$ROOT/s$seed-clip") $FIXED" "$start"
  fi
  # The same aim set during the run itself: κ_G moves at each iteration's end so that the median
  # argument is about 2 (dpail.generated_median_arg), no clip run needed.
  dpail_run "$seed" kappa-g-auto "dpail.generated_median_arg=2" "$start"
  # The control: the same start trained on by Diffusion-BC for about one DPAIL run's wall-clock.
  more="$ROOT/s$seed-bc-more"
  if [ ! -f "$more/eval-s5.json" ]; then
    extra=$BC_MORE_STEPS
    if [ ! -d "$more" ]; then
      cp -r "$bc" "$more"
      rm -f "$more"/eval-s*.json
    fi
    log "seed $seed: Diffusion-BC continued for $extra steps (a DPAIL run's wall-clock)"
    "$DPAIL" bc --config $CONFIG --resume --run-dir "$more" --steps $((BC_STEPS + extra)) \
      --save-every 1000 --set "learner.seed=$seed" --set "demos.seed=$seed" >/dev/null
    evaluate "$more"
  fi
  # The medium recipe from the longer start: does the main job's spare time belong to BC?
  dpail_run "$seed" bc-more-auto "dpail.generated_median_arg=2" "$more/policy.safetensors"
done
table
