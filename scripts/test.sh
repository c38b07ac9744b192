#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs MuJoCo and the MJCF assets into .deps/ (once),
# then builds and runs every test of the workspace in the release profile (the same build the main
# job uses, so nothing is compiled twice).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo test --release --workspace --locked "$@"
