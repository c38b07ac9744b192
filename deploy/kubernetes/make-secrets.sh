#!/usr/bin/env bash
# Makes what the learner and actors authenticate with, into deploy/kubernetes/secrets/ (kept
# out of git): a bearer token, a CA, and the learner's certificate from it, valid for the
# Service name (dpail-learner, in any namespace) and for localhost (port-forwards, the podman
# play). kustomization.yaml turns the folder into the Secret `dpail-secrets`. Existing files
# are kept: remove the folder to make new ones.
#
#   deploy/kubernetes/make-secrets.sh [NAMESPACE]     (default: default)
set -euo pipefail
cd "$(dirname "$0")"
ns=${1:-default}
mkdir -p secrets
cd secrets
[ -f token ] || { head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > token; }
if [ ! -f ca.pem ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
    -subj "/CN=dpail CA" -keyout ca-key.pem -out ca.pem \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign" 2>/dev/null
fi
if [ ! -f learner.pem ]; then
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=dpail-learner" \
    -keyout learner-key.pem -out learner.csr 2>/dev/null
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth" \
    "subjectAltName=DNS:dpail-learner,DNS:dpail-learner.$ns,DNS:dpail-learner.$ns.svc,DNS:dpail-learner.$ns.svc.cluster.local,DNS:localhost,IP:127.0.0.1" \
    > learner.ext
  openssl x509 -req -in learner.csr -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 365 \
    -extfile learner.ext -out learner.pem 2>/dev/null
  rm -f learner.csr learner.ext ca.srl
fi
chmod 600 token ca-key.pem learner-key.pem
echo "secrets in $(pwd): token, ca.pem, learner.pem, learner-key.pem"
