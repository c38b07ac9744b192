# The recipe the result scripts share, sourced by them: a Diffusion-BC start, then DPAIL from
# it through the learner and 2 actors, each resumed from its checkpoint when unfinished and
# skipped when done. Needs $DPAIL and a `log` function.

# bc_start DIR STEPS MESSAGE ARGS…: `dpail bc` into DIR up to STEPS steps (ARGS: its --config
# and --set's); MESSAGE is logged when there is work to do.
bc_start() {
  local dir=$1 steps=$2 message=$3
  shift 3
  if [ -f "$dir/policy.safetensors" ] && grep -q "\"step\":$steps," "$dir/metrics.jsonl" 2>/dev/null; then
    return 0
  fi
  log "$message"
  local resume=()
  [ -d "$dir/checkpoints" ] && resume=(--resume)
  "$DPAIL" bc --run-dir "$dir" --steps "$steps" --save-every 1000 "$@" "${resume[@]}" >/dev/null
}

# dpail_from RUN BC ITERATIONS MESSAGE ARGS…: `dpail train` into RUN for ITERATIONS iterations
# from BC's policy (ARGS: its --config and --set's, used when RUN starts; a resumed run keeps
# the config it was started with).
dpail_from() {
  local run=$1 bc=$2 iterations=$3 message=$4
  shift 4
  if grep -q '"completed": true' "$run/summary.json" 2>/dev/null; then
    return 0
  fi
  log "$message"
  if [ -d "$run/checkpoints" ]; then
    "$DPAIL" train --resume --run-dir "$run" --actors 2 --listen 127.0.0.1:0 --quiet >/dev/null
  else
    "$DPAIL" train --run-dir "$run" --actors 2 --listen 127.0.0.1:0 --quiet \
      --set "learner.init_policy=$bc/policy.safetensors" --set learner.warm_start_steps=0 \
      --set "learner.iterations=$iterations" "$@" >/dev/null
  fi
}
