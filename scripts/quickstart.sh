#!/usr/bin/env bash
# Set up (idempotently), then run the main job. Until the agent lands this is the
# environment preview: dmc/walker_walk over real video, written to runs/preview.png.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p runs
target/release/cip envs --preview dmc/walker_walk --set distractor=video --out runs/preview.png "$@"
