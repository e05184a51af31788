#!/usr/bin/env bash
# The CUDA build of `cip`, on any Linux machine, with or without a GPU, idempotently:
#   1. the CUDA 13.0 toolkit from PyPI's wheels (nvcc, cudart, nvrtc, cuBLAS, cuRAND, CCCL)
#      into .venv-cuda/ (about 1.5 GB), every part pinned to 13.0.x: the H100 machine's driver
#      (580) is CUDA 13.0, and PTX from a newer nvcc does not load there
#   2. .cuda/lib: the CUDA libraries under the unversioned names the linker looks for and the
#      versioned ones a run loads; .cuda/stub: a link-only libcuda.so for machines without a
#      driver (it is never on a run's library path)
#   3. `cargo build --release --features cuda` into target/cuda/ (the CPU build is untouched)
# Usage: bash scripts/setup-cuda.sh [--check]   (--check: `cargo check`, as CI does)
# Environment: CUDA_COMPUTE_CAP (default 90, the H100), PYTHON (the venv's interpreter).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
say() { printf '\033[1m[setup-cuda]\033[0m %s\n' "$*"; }
MODE=build
case "${1:-}" in
  "") ;;
  --check) MODE=check ;;
  *) echo "setup-cuda.sh: unknown argument '$1' (expected nothing or --check)" >&2; exit 2 ;;
esac

# -- 1. toolkit wheels ----------------------------------------------------------------------
WHEELS=(
  "cuda-toolkit[nvcc,cudart,nvrtc,cublas,curand,cccl]==13.0.2"
  "nvidia-cuda-nvcc==13.0.88" "nvidia-nvvm==13.0.88" "nvidia-cuda-crt==13.0.88"
)
STAMP=.venv-cuda/.wheels
want=$(printf '%s\n' "${WHEELS[@]}" | sha256sum | cut -d' ' -f1)
if [ ! -x .venv-cuda/bin/python ] || [ "$(cat "$STAMP" 2>/dev/null)" != "$want" ]; then
  say "installing the CUDA 13.0 toolkit wheels into .venv-cuda"
  [ -x .venv-cuda/bin/python ] || "${PYTHON:-python3}" -m venv .venv-cuda
  .venv-cuda/bin/python -m pip install -q --disable-pip-version-check "${WHEELS[@]}"
  echo "$want" > "$STAMP"
fi
SITE=$(.venv-cuda/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
CU=$SITE/nvidia/cu13
[ -x "$CU/bin/nvcc" ] || { echo "setup-cuda.sh: no nvcc in $CU/bin after the install" >&2; exit 1; }

# -- 2. links and the driver stub -------------------------------------------------------------
mkdir -p .cuda/lib .cuda/stub
for lib in "$CU"/lib/lib*.so.*; do
  # The unversioned name for the linker, the versioned one for the loader at run time.
  base=$(basename "$lib"); ln -sfn "$lib" ".cuda/lib/${base%%.so.*}.so"; ln -sfn "$lib" ".cuda/lib/$base"
done
if [ ! -e .cuda/stub/libcuda.so ]; then
  # Every driver entry point cuda.h declares, under its plain and its versioned (_v2) names:
  # only the names matter to the linker; a run loads the driver's real libcuda.so.1.
  grep -ohE "CUDAAPI +cu[A-Za-z0-9_]+|^#define +cu[A-Za-z0-9_]+ +cu[A-Za-z0-9_]+" "$CU/include/cuda.h" \
    | awk '{print $NF}' | sort -u | sed 's/.*/void &(void) {}/' > .cuda/stub/cuda_stub.c
  cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o .cuda/stub/libcuda.so .cuda/stub/cuda_stub.c
fi

# -- 3. build -------------------------------------------------------------------------------
export CUDA_HOME=$CU CUDA_ROOT=$CU CUDA_PATH=$CU
export PATH=$CU/bin:$PATH
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
export LIBRARY_PATH=$ROOT/.cuda/lib:$ROOT/.cuda/stub${LIBRARY_PATH:+:$LIBRARY_PATH}
export RUSTFLAGS="${RUSTFLAGS:-} -L native=$ROOT/.cuda/lib -L native=$ROOT/.cuda/stub"
[ -x .venv/bin/python ] && export PYO3_PYTHON=$ROOT/.venv/bin/python
say "cargo $MODE --release --features cuda (compute capability $CUDA_COMPUTE_CAP)"
cargo "$MODE" --release --quiet --features cuda --target-dir target/cuda
[ "$MODE" = check ] && { say "the cuda feature compiles"; exit 0; }
say "ready: $ROOT/target/cuda/release/cip  (run it with the driver's libcuda, not .cuda/stub:"
say "  LD_LIBRARY_PATH=$ROOT/.cuda/lib target/cuda/release/cip train ... --set train.device=cuda)"
