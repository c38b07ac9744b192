#!/usr/bin/env bash
# Plays deploy/kubernetes under `podman kube play` (Debian's podman 4.3, as root) and puts the
# deployment through its faults: the learner pod and 2 actor pods train the Maze2d run of
# config.yaml over gRPC with TLS and the token; `dpail status` reads the run from the host;
# one actor pod is deleted (the run goes on with the other); the learner pod is deleted and
# played again, as the StatefulSet would recreate it (it resumes from its volume); the run
# must end at its last iteration and version, and the learner's and the remaining actor's
# metrics ports are scraped (the actor reconnected to the new learner). Prints one JSON
# line of what it saw; exits non-zero if any check fails. Cleans up what it made.
#
#   deploy/podman/play.sh                  (PORT=50151 IMAGE=localhost/dpail:latest)
#
# deploy/podman/render.py says what podman 4.3 lacks and what stands in for it.
set -euo pipefail
cd "$(dirname "$0")/../.."
export CONTAINERS_CONF=${CONTAINERS_CONF:-$PWD/deploy/podman/containers.conf}
IMAGE=${IMAGE:-localhost/dpail:latest}
PORT=${PORT:-50151}
DPAIL=${DPAIL:-target/release/dpail}
work=$(mktemp -d)
log() { echo "[play $(date -u +%H:%M:%S)] $*" >&2; }
# The pods and the run's volume, before (a run that stopped half-way) and after.
remove_deployment() {
  podman pod rm -f -i -t 2 dpail-learner dpail-actors-pod-0 dpail-actors-pod-1 >/dev/null 2>&1 || true
  podman volume rm -f dpail-learner-run >/dev/null 2>&1 || true
}
trap 'remove_deployment; rm -rf "$work"' EXIT
remove_deployment

[ -x "$DPAIL" ] || { scripts/setup.sh; cargo build --release --locked --bin dpail; }
# The image of this build (8 s when the binary is built).
deploy/container/build.sh "$IMAGE" >&2
deploy/kubernetes/make-secrets.sh >/dev/null
# The pods run as uid 1000; the secret files are the host's (a Secret volume on a cluster).
cp -r deploy/kubernetes/secrets "$work/secrets"
chown -R 1000:1000 "$work/secrets"
python3 deploy/podman/render.py deploy/kubernetes "$work/secrets" "$PORT" "$IMAGE" "$work/yaml"
podman network exists dpail || podman network create dpail >/dev/null

play() { podman kube play --network dpail --configmap deploy/kubernetes/config.yaml "$1" >/dev/null; }
status() {
  "$DPAIL" status --json --learner "localhost:$PORT" --tls-ca deploy/kubernetes/secrets/ca.pem \
    --tls-domain dpail-learner --token-file deploy/kubernetes/secrets/token 2>/dev/null
}
field() { python3 -c "import json,sys; print(json.load(sys.stdin)$1)"; }
# Waits until the learner's status satisfies the Python condition on `s` (the status JSON).
wait_for() {
  local cond=$1 limit=${2:-600} t=0
  while (( t < limit )); do
    if s=$(status) && python3 -c "import json,sys; s=json.loads(sys.argv[1]); sys.exit(0 if ($cond) else 1)" "$s"; then
      echo "$s"
      return 0
    fi
    sleep 2
    t=$((t + 2))
  done
  log "timed out waiting for: $cond"
  return 1
}

podman kube play "$work/yaml/volumes.yaml" >/dev/null
start=$SECONDS
play "$work/yaml/learner.yaml"
play "$work/yaml/actors.yaml"
log "learner and 2 actor pods started"
s=$(wait_for "s['iteration'] >= 2")
live=$(echo "$s" | field "['actors']" | python3 -c "import ast,sys; print(sum(a['live'] for a in ast.literal_eval(sys.stdin.read())))")
log "iteration $(echo "$s" | field "['iteration']"), $live live actors; deleting actor pod 1"
podman pod rm -f -t 2 dpail-actors-pod-1 >/dev/null
s=$(wait_for "s['iteration'] >= 5")
before=$(echo "$s" | field "['iteration']")
log "iteration $before with one actor; deleting the learner pod"
podman pod rm -f -t 5 dpail-learner >/dev/null
play "$work/yaml/learner.yaml"
log "learner pod played again on its volume"
s=$(wait_for "s['phase'] == 'finished'" 900)
metrics=$(curl -sf "http://localhost:$((PORT + 1))/metrics")
# The remaining actor's own page, at its pod's address on the podman network.
ip=$(podman inspect -f '{{(index .NetworkSettings.Networks "dpail").IPAddress}}' \
  "$(podman pod inspect -f '{{.InfraContainerID}}' dpail-actors-pod-0)")
actor_metrics=$(curl -sf "http://$ip:9100/metrics" || true)
resumed=$(podman volume inspect -f '{{.Mountpoint}}' dpail-learner-run)/run/learner.json
python3 - "$s" "$metrics" "$resumed" "$before" "$((SECONDS - start))" "$actor_metrics" <<'PY'
import json, sys
s, metrics, learner_json, before, wall = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
actor = {l.split()[0]: float(l.split()[1]) for l in sys.argv[6].splitlines() if l and not l.startswith("#")}
learner = json.load(open(learner_json))
iteration = [l for l in metrics.splitlines() if l.startswith("dpail_learner_iteration ")]
out = {
    "iteration": s["iteration"], "iterations": s["iterations"],
    "snapshot_version": s["snapshot_version"], "transitions_total": s["transitions_total"],
    "resumed": learner["resumed"], "learner_deleted_at_iteration": before,
    "actors_registered": len(s["actors"]), "unauthenticated_calls": s["unauthenticated_calls"],
    "metrics_iteration": iteration[0].split()[1] if iteration else None,
    "actor_transitions_sent": actor.get("dpail_actor_transitions_sent_total"),
    "actor_connections": actor.get("dpail_actor_connections_total"), "wall_s": wall,
}
print(json.dumps(out))
ok = (s["iteration"] == s["iterations"] and s["snapshot_version"] == s["iterations"]
      and learner["resumed"] and iteration and float(iteration[0].split()[1]) == s["iterations"]
      and actor.get("dpail_actor_connections_total", 0) >= 2)
sys.exit(0 if ok else 1)
PY
