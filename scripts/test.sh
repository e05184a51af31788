#!/usr/bin/env bash
# Set up (idempotently, see scripts/setup.sh), then run every test: pytest for envs_py, then
# the Rust unit and integration tests, which drive the real environments through pyo3.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PYO3_PYTHON=$PWD/.venv/bin/python
.venv/bin/python -m pytest -q envs_py/tests
cargo test --release
