#!/usr/bin/env bash
# The GPU check, for the H100 machine this project borrows at times (one H100, Python 3.12
# with numpy and PyTorch cu130, driver 580, no network). Everything else it needs travels
# from here in target/bundle/ (at most 64 MiB): the CUDA build of cip, gzipped, and the
# libpython3.11 that the binary links. CUDA's libraries come from that machine's PyTorch
# wheels, the driver from the machine.
#
#   bash scripts/device_check.sh --dry-run   here: build the bundle, check its size, and run
#                                            from it what needs no GPU
#   bash scripts/device_check.sh             on the GPU machine (carry target/bundle); about
#                                            4 minutes
#
# On the GPU it runs `cip bench parity` (the world-model loss and every gradient against the
# CPU), `cip bench rssm` (block by block against fused), `cip bench world-model --peer`
# (against PyTorch CUDA eager on the same card) and `cip bench actor-critic --peer`, and prints a
# table last, with the GPU's peak memory. Not yet: a paper-scale `cip train` there, which needs an env bridge that does
# not embed this machine's Python (see docs/gpu.md).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
BUNDLE=target/bundle
LIMIT=$((64 * 1024 * 1024))
say() { printf '\033[1m[device-check]\033[0m %s\n' "$*"; }
DRY=0
case "${1:-}" in
  "") ;;
  --dry-run) DRY=1 ;;
  *) echo "device_check.sh: unknown argument '$1' (expected nothing or --dry-run)" >&2; exit 2 ;;
esac

build_bundle() {
  bash scripts/setup-cuda.sh
  mkdir -p "$BUNDLE"
  strip -o "$BUNDLE/cip" target/cuda/release/cip
  gzip -f -9 "$BUNDLE/cip"
  local py
  py=$(.venv/bin/python -c 'import os, sysconfig as s; print(os.path.join(s.get_config_var("LIBDIR"), s.get_config_var("INSTSONAME")))')
  strip -o "$BUNDLE/$(basename "$py")" "$py"
  local size
  size=$(du -cb "$BUNDLE"/* | tail -1 | cut -f1)
  say "bundle: $BUNDLE, $((size / 1024 / 1024)) MiB of at most 64"
  [ "$size" -le "$LIMIT" ] || { echo "device_check.sh: the bundle is over 64 MiB" >&2; exit 1; }
}

# The binary, unpacked next to its libpython.
unpack() {
  RUN=$(mktemp -d)
  gunzip -c "$BUNDLE/cip.gz" > "$RUN/cip"
  chmod +x "$RUN/cip"
  cp "$BUNDLE"/libpython* "$RUN/"
}

if [ "$DRY" = 1 ]; then
  build_bundle
  unpack
  # Here there is no driver: the link-only stub lets the binary load; nothing calls CUDA.
  ln -s "$ROOT/.cuda/stub/libcuda.so" "$RUN/libcuda.so.1"
  site=$(.venv-cuda/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  export LD_LIBRARY_PATH=$RUN:$site/nvidia/cu13/lib
  "$RUN/cip" bench parity --device cpu --size 2x4 | tail -1
  "$RUN/cip" bench rssm --device cpu --observe 4x5 --imagine 16x3 --rounds 1 | tail -1
  "$RUN/cip" bench world-model --device cpu --sizes 2x4 --steps 1 | tail -1
  "$RUN/cip" bench actor-critic --device cpu --sizes 2x4 --steps 1 | tail -1
  say "dry run passed: the bundle starts and runs its CPU paths"
  exit 0
fi

[ -f "$BUNDLE/cip.gz" ] || { echo "device_check.sh: no $BUNDLE/cip.gz: build it with --dry-run first" >&2; exit 1; }
command -v nvidia-smi >/dev/null || { echo "device_check.sh: no nvidia-smi: this machine has no NVIDIA driver" >&2; exit 1; }
unpack
PY=${PYTHON:-python3}
CUDA_LIBS=$("$PY" -c 'import os, nvidia; print(":".join(sorted({os.path.dirname(os.path.join(r, f)) for p in nvidia.__path__ for r, _, fs in os.walk(p) for f in fs if ".so" in f})))')
export LD_LIBRARY_PATH=$RUN:$CUDA_LIBS
export CIP_BENCH_PYTHON=$PY
OUT=${OUT:-$RUN}
nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 > "$OUT/memory.csv" &
WATCH=$!
trap 'kill $WATCH 2>/dev/null || true' EXIT
gpu=$(nvidia-smi --query-gpu=name,driver_version --format=csv,noheader)
status=0
timeout 120 "$RUN/cip" bench parity --device cuda --size 4x10 | tee "$OUT/parity.txt" || status=1
timeout 120 "$RUN/cip" bench rssm --device cuda | tee "$OUT/rssm.txt" || status=1
timeout 240 "$RUN/cip" bench world-model --device cuda --peer --steps 5 --rounds 2 | tee "$OUT/world_model.txt" || status=1
timeout 90 "$RUN/cip" bench actor-critic --device cuda --peer --steps 3 | tee "$OUT/actor_critic.txt" || status=1
kill $WATCH 2>/dev/null || true
peak=$(sort -n "$OUT/memory.csv" | tail -1)
echo
echo "| check | result |"
echo "|---|---|"
echo "| GPU, driver | $gpu |"
echo "| parity against the CPU | $(tail -2 "$OUT/parity.txt" | head -1) |"
for rollout in observe imagine; do
  echo "| rssm $rollout: blocks / fused ms (ratio) | $(grep "^$rollout " "$OUT/rssm.txt" | awk '{print $3 " / " $4 " (" $5 ")"}') |"
done
for size in 16x50 50x50; do
  echo "| world-model update $size: ours / PyTorch ms (ratio) | $(grep "^$size " "$OUT/world_model.txt" | awk '{print $2 " / " $3 " (" $4 ")"}') |"
done
for size in 16x50 50x50; do
  echo "| actor-critic update $size (H = 15 from every state): ours / PyTorch ms (ratio) | $(grep "^$size " "$OUT/actor_critic.txt" | awk '{print $2 " / " $3 " (" $4 ")"}') |"
done
echo "| peak GPU memory | ${peak:-?} MiB |"
exit $status
