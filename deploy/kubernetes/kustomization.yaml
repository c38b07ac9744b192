# dpail on Kubernetes: one learner (StatefulSet with its run folder on a volume) and N actors
# (a Deployment) training over gRPC with TLS and a bearer token. First
# `deploy/kubernetes/make-secrets.sh`, then `kubectl apply -k deploy/kubernetes`; the run's
# config is the ConfigMap in config.yaml (replace it with your task's). docs/deploy.md has the
# walk-through; deploy/podman/play.sh runs these files under `podman kube play`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - config.yaml
  - learner.yaml
  - actors.yaml
secretGenerator:
  - name: dpail-secrets
    files:
      - secrets/token
      - secrets/ca.pem
      - secrets/learner.pem
      - secrets/learner-key.pem
generatorOptions:
  disableNameSuffixHash: true
images:
  - name: dpail
    newName: localhost/dpail
    newTag: latest
