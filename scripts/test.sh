#!/usr/bin/env bash
# Set up (idempotently, see scripts/setup.sh), then check the style (rustfmt, clippy, ruff) and
# run every test: pytest for envs_py, then the Rust unit and integration tests, which drive
# the real environments through pyo3. Last, `cargo check --features cuda` with the pinned
# CUDA toolkit wheels (scripts/setup-cuda.sh --check; about 12 min cold on 2 cores), so the
# GPU path compiles though no GPU is here; CIP_SKIP_CUDA_CHECK=1 skips it. For a quick inner
# loop while editing:
#   cargo test --release --lib
#
# Each step is named and timed, and the times are summed up at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
times=()
step() {
  local name=$1 start=$SECONDS
  shift
  echo "== $name"
  "$@"
  times+=("$(printf '%-34s %5d s' "$name" $((SECONDS - start)))")
}
step "setup (apt, venv, release build)" bash scripts/setup.sh
export PYO3_PYTHON=$PWD/.venv/bin/python
step "rustfmt" cargo fmt --check
step "clippy -D warnings" cargo clippy --release --all-targets --quiet -- -D warnings
step "ruff check and format" bash -c '.venv/bin/ruff check envs_py bench scripts && .venv/bin/ruff format --check envs_py bench scripts'
step "pytest (envs_py)" .venv/bin/python -m pytest -q envs_py/tests
# The SLURM sweep test starts real slurmctld/slurmd daemons; it runs on its own, timed apart.
step "cargo test, all but SLURM" cargo test --release -- --skip a_slurm_sweep_requeues
step "cargo test, SLURM sweep" cargo test --release --test sweep_slurm
if [ "${CIP_SKIP_CUDA_CHECK:-0}" != 1 ]; then
  step "CUDA build check (cargo check)" bash scripts/setup-cuda.sh --check
fi
echo "== times"
printf '%s\n' "${times[@]}"
