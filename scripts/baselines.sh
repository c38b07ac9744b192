#!/usr/bin/env bash
# The paper's Gaussian-policy baselines (issue 22), per task and training seed:
# - METHOD=bc (the default): a Gaussian MLP policy fitted to the expert's (state, action) pairs
#   by maximum likelihood (`dpail bc --set learner.method=bc`), saved after each of STAGES steps;
# - METHOD=asaf: ASAF through the learner and 2 actors (`dpail train --set learner.method=asaf`)
#   with the paper's settings where they fit (ASAF_SET), a checkpoint every ASAF_EVERY
#   iterations, each one a stage;
# - METHOD=gail: GAIL with PPO the same way (`--set learner.method=gail`, GAIL_SET, GAIL_EVERY);
# - METHOD=infogail: GAIL with a policy conditioned on a code drawn per episode (the configs'
#   gaussian.latent_codes = 8) and the code's posterior paid as a mutual-information reward
#   (gail.info_weight: Table 2's coef MI per task), GAIL's settings otherwise (INFOGAIL_SET);
#   the evaluation also counts each code's goals (`latent` in the eval files);
# - METHOD=drail, METHOD=diffail: GAIL's loop with DRAIL's conditional or DiffAIL's
#   unconditional diffusion discriminator (`[diffusion_discriminator]`), GAIL's settings
#   (GAIL_SET) with the paper's discriminator learning rate (Table 2: DRAIL 3e-4, DiffAIL 2e-4).
# Every stage × temperature is evaluated as the paper does (5 seeds × 50 episodes) on
# evaluation seeds 0–4, the best one is chosen there and evaluated on fresh seeds 5–9.
#
# Resumable: each step is skipped when its output exists, and an unfinished run continues from
# its checkpoint.
#
#   scripts/baselines.sh                       # both mazes, training seeds 0 1 2, into runs/baselines
#   TASKS=maze2d-medium SEEDS=0 scripts/baselines.sh
#   METHOD=asaf scripts/baselines.sh           # ASAF on both mazes, runs named maze2d-medium-asaf-s0, …
#   scripts/baselines.sh table                 # the results so far (markdown, from eval files)
#   TASKS="halfcheetah walker2d ant antgoal" scripts/baselines.sh   # the locomotion tasks
#   TASKS=ant DATASET=ant-authors.safetensors LABEL=authors scripts/baselines.sh
#                                              # another dataset (`dpail demos import` of the
#                                              # authors' buffers), runs named ant-authors-bc-s0, …
set -euo pipefail
cd "$(dirname "$0")/.."
DPAIL=${DPAIL:-target/release/dpail}
ROOT=${ROOT:-runs/baselines}
TASKS=${TASKS:-maze2d-medium maze2d-large}
SEEDS=${SEEDS:-0 1 2}
METHOD=${METHOD:-bc}
# ASAF as the paper runs it (Table 2: w = 64, lr 3e-4, m = 10 000 transitions per iteration,
# K = 100 iterations on the mazes; its Gaussian policy [64, 64]), from a random policy sampled
# at temperature 1 (the policy its discriminator assumes); 100 steps of 64 + 64 windows per
# iteration (the paper gives none). subtrajectory_len 256 lets 193 windows start in each piece.
ASAF_SET=${ASAF_SET:-learner.warm_start_steps=0 actor.temperature=1 actor.subtrajectory_len=256 learner.transitions_per_iteration=10000 learner.updates_per_iteration=100 learner.batch_size=64 learner.iterations=100 gaussian.hidden=64 eval.every=0}
ASAF_EVERY=${ASAF_EVERY:-10}
# GAIL as the paper runs it on the mazes (Tables 2 and 3: m = 10 000 transitions and K = 100
# iterations, policy and discriminator lr 3e-4, PPO's 40 epochs, clip 0.2, γ 0.995, λ 0.97, the
# penalty reward log D; its Gaussian policy [64, 64]) from a random policy at temperature 1:
# 400 steps of 16 windows of 64 transitions per iteration, about PPO's 40 epochs of 1000-pair
# minibatches over the iteration's data.
GAIL_SET=${GAIL_SET:-learner.warm_start_steps=0 actor.temperature=1 actor.subtrajectory_len=256 learner.transitions_per_iteration=10000 learner.updates_per_iteration=400 learner.batch_size=16 learner.iterations=100 gaussian.hidden=64 eval.every=0}
# On the MuJoCo tasks GAIL takes the paper's survival reward −log(1 − D) (appendix D; the
# actors mark falls, so a fall ends the reward to come), γ 0.99 and PPO's 50 epochs (Table 3:
# 500 steps of 16 windows of 64 over 10 000 transitions); cut for 2 cores: 10 000 transitions
# and 100 iterations per run where the paper rolls out 50 000 for 200 (Ant 10 000, AntGoal 600).
GAIL_LOCOMOTION_SET=${GAIL_LOCOMOTION_SET:-gail.reward=survival gail.gamma=0.99 learner.updates_per_iteration=500}
GAIL_EVERY=${GAIL_EVERY:-10}
INFOGAIL_SET=${INFOGAIL_SET:-$GAIL_SET}
DRAIL_SET=${DRAIL_SET:-$GAIL_SET gail.discriminator_lr=3e-4}
DIFFAIL_SET=${DIFFAIL_SET:-$GAIL_SET gail.discriminator_lr=2e-4}
case $METHOD in
  bc)   STAGES=${STAGES:-10000 20000 40000 80000}; KEY=step ;;
  asaf|gail|infogail|drail|diffail) STAGES=${STAGES:-10 20 30 40 50 60 70 80 90 100}; KEY=iteration ;;
  *) echo "METHOD is bc, asaf, gail, infogail, drail or diffail" >&2; exit 1 ;;
esac
ONLINE_SET=ASAF_SET; EVERY=$ASAF_EVERY
case $METHOD in
  gail) ONLINE_SET=GAIL_SET; EVERY=$GAIL_EVERY ;;
  infogail) ONLINE_SET=INFOGAIL_SET; EVERY=$GAIL_EVERY ;;
  drail) ONLINE_SET=DRAIL_SET; EVERY=$GAIL_EVERY ;;
  diffail) ONLINE_SET=DIFFAIL_SET; EVERY=$GAIL_EVERY ;;
esac
TEMPERATURES=${TEMPERATURES:-0 0.5 1}
EPISODES=${EPISODES:-50}
DATASET=${DATASET:-}   # empty: the config's learner.dataset
LABEL=${LABEL:-}       # a name part for runs on another dataset
LISTEN=${LISTEN:-127.0.0.1:0}  # the learner's address (port 0: a free one, so runs can share a host)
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
    run="$ROOT/$task${LABEL:+-$LABEL}-$METHOD-s$seed"
    data=()
    [ -n "$DATASET" ] && data=(--set "learner.dataset=$DATASET")
    mkdir -p "$run/stages" "$run/select" "$run/chosen"
    if [ "$METHOD" != bc ]; then
      last=${STAGES##* }
      if [ ! -f "$run/stages/policy-$last.ckpt" ]; then
        log "$task seed $seed: $METHOD to iteration $last"
        resume=()
        [ -d "$run/checkpoints" ] && resume=(--resume)
        sets=()
        for kv in ${!ONLINE_SET}; do sets+=(--set "$kv"); done
        if [[ $METHOD == gail || $METHOD == infogail || $METHOD == drail || $METHOD == diffail ]] && [[ $task != maze2d-* ]]; then
          for kv in $GAIL_LOCOMOTION_SET; do sets+=(--set "$kv"); done
        fi
        "$DPAIL" train --config "$config" --run-dir "$run" --listen "$LISTEN" --set "learner.method=$METHOD" "${sets[@]}" \
          --set "learner.checkpoint_every=$EVERY" --set learner.keep_checkpoints=1000 \
          --set "learner.seed=$seed" --set "demos.seed=$seed" "${data[@]}" "${resume[@]}" >/dev/null
        for it in $STAGES; do
          ck=$(printf '%s/checkpoints/iter-%06d.ckpt' "$run" "$it")
          cp "$ck" "$run/stages/policy-$it.ckpt.tmp" && mv "$run/stages/policy-$it.ckpt.tmp" "$run/stages/policy-$it.ckpt"
        done
      fi
    fi
    for steps in $STAGES; do
      stage="$run/stages/policy-$steps.safetensors"
      [ "$METHOD" != bc ] && stage="$run/stages/policy-$steps.ckpt"
      if [ "$METHOD" = bc ] && [ ! -f "$stage" ]; then
        log "$task seed $seed: BC to $steps steps"
        resume=()
        [ -d "$run/checkpoints" ] && resume=(--resume)
        "$DPAIL" bc --config "$config" --run-dir "$run" --steps "$steps" --save-every 2000 \
          --set learner.method=bc --set "learner.seed=$seed" --set "demos.seed=$seed" \
          "${data[@]}" "${resume[@]}" >/dev/null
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
    read -r steps t < <(python3 - "$run" "$KEY" <<'PY'
import json, os, sys
run, key = sys.argv[1], sys.argv[2]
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
wall = next(m["wall_s"] for m in metrics if m.get(key) == steps)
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
      stage="$run/stages/policy-$steps.safetensors"
      [ "$METHOD" != bc ] && stage="$run/stages/policy-$steps.ckpt"
      "$DPAIL" eval --run "$run" --checkpoint "$stage" \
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
