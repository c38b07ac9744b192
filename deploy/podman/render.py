"""The Kubernetes manifests of deploy/kubernetes as Debian's podman 4.3 `kube play` takes them.

Podman 4.3 lacks three things the manifests use, so this writes equivalents into OUT_DIR:
- StatefulSet is not a kind it plays: the learner becomes a Pod of the same name and spec, its
  volumeClaimTemplate a PersistentVolumeClaim played once (a podman volume that outlives the
  pod, as the claim outlives a StatefulSet's pod). Podman ignores fsGroup; the fresh volume
  takes its owner from the image's mount point, which the image gives to its user.
- Secret volumes crash it (a nil dereference in VolumeFromSecret): they become read-only
  hostPath mounts of SECRETS_DIR, the files make-secrets.sh wrote.
- Services are not played: pods on one podman network find each other by pod name, so the
  learner Pod keeps the Service's name; its gRPC port is published on the host at HOST_PORT
  for `dpail status`, its metrics port at HOST_PORT + 1.
- A containerPort without a hostPort is published on the host anyway, so the actor
  replicas' metrics ports (all 9100) would collide: the actors' `ports` are dropped (the
  port still listens inside each pod).
Everything else (args, ports, the ConfigMap, the Deployment's replicas, resources, probes,
which podman keeps or ignores) passes through unchanged.

The image named `dpail` in the manifests (kustomization.yaml's `images` rewrites it on a
cluster) becomes IMAGE.

  python3 render.py MANIFEST_DIR SECRETS_DIR HOST_PORT IMAGE OUT_DIR
"""
import copy
import os
import sys

import yaml


def secret_to_host_path(spec, secrets_dir):
    for v in spec.get("volumes", []):
        if "secret" in v:
            del v["secret"]
            v["hostPath"] = {"path": secrets_dir, "type": "Directory"}


def set_image(spec, image):
    for c in spec["containers"]:
        if c["image"] == "dpail":
            c["image"] = image


def main(manifests, secrets_dir, host_port, image, out):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(manifests, "learner.yaml")) as f:
        docs = [d for d in yaml.safe_load_all(f) if d]
    (sts,) = [d for d in docs if d["kind"] == "StatefulSet"]
    tmpl = sts["spec"]["template"]
    pod = {
        "apiVersion": "v1",
        "kind": "Pod",
        "metadata": {
            "name": sts["metadata"]["name"],
            "labels": tmpl["metadata"]["labels"],
            "annotations": tmpl["metadata"].get("annotations", {}),
        },
        "spec": copy.deepcopy(tmpl["spec"]),
    }
    spec = pod["spec"]
    secret_to_host_path(spec, secrets_dir)
    set_image(spec, image)
    claims = []
    for t in sts["spec"].get("volumeClaimTemplates", []):
        name = f"{sts['metadata']['name']}-{t['metadata']['name']}"
        claims.append({
            "apiVersion": "v1",
            "kind": "PersistentVolumeClaim",
            "metadata": {"name": name},
            "spec": t["spec"],
        })
        spec["volumes"].append(
            {"name": t["metadata"]["name"], "persistentVolumeClaim": {"claimName": name}})
    # gRPC on the host at HOST_PORT, metrics at HOST_PORT + 1.
    for c in spec["containers"]:
        for p in c.get("ports", []):
            if p.get("name") == "grpc":
                p["hostPort"] = int(host_port)
            if p.get("name") == "metrics":
                p["hostPort"] = int(host_port) + 1
    with open(os.path.join(out, "volumes.yaml"), "w") as f:
        yaml.safe_dump_all(claims, f, sort_keys=False)
    with open(os.path.join(out, "learner.yaml"), "w") as f:
        yaml.safe_dump(pod, f, sort_keys=False)
    with open(os.path.join(manifests, "actors.yaml")) as f:
        actors = [d for d in yaml.safe_load_all(f) if d]
    for d in actors:
        spec = d["spec"]["template"]["spec"]
        secret_to_host_path(spec, secrets_dir)
        set_image(spec, image)
        # Podman publishes a containerPort on the host even without a hostPort, and the
        # replicas cannot all have the same one: their metrics stay inside the pod network.
        for c in spec["containers"]:
            c.pop("ports", None)
    with open(os.path.join(out, "actors.yaml"), "w") as f:
        yaml.safe_dump_all(actors, f, sort_keys=False)


if __name__ == "__main__":
    main(*sys.argv[1:])
