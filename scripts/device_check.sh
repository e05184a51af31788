#!/usr/bin/env bash
# The GPU check, for the H100 machine this project borrows at times (one H100, Python 3.12
# with numpy and PyTorch cu130, driver 580, no network). Everything else it needs travels
# from here in target/bundle/ (at most 64 MiB): the CUDA build of cip, gzipped, the
# libpython3.11 that the binary links, and a Python 3.11 for the envs (its standard library
# and the packages cartpole_factors needs: numpy and gymnasium). CUDA's libraries come from
# that machine's PyTorch wheels, the driver from the machine.
#
#   bash scripts/device_check.sh --dry-run   here: build the bundle, check its size, and run
#                                            from it what needs no GPU
#   bash scripts/device_check.sh             on the GPU machine (carry target/bundle); about
#                                            7 minutes
#
# On the GPU it runs `cip bench parity` (the world-model loss and every gradient against the
# CPU), `cip bench rssm` (block by block against fused), `cip bench world-model --peer`
# (against PyTorch CUDA eager on the same card) and `cip bench actor-critic --peer`, and prints a
# then 150 s of a paper-scale `cip train` of CIP on cartpole_factors
# (configs/cip_cartpole_factors.toml) on the GPU, and prints a table last: env steps/s,
# updates/s and the GPU's peak memory.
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
  bundle_python
  local size
  size=$(du -cb "$BUNDLE"/* | tail -1 | cut -f1)
  say "bundle: $BUNDLE, $((size / 1024 / 1024)) MiB of at most 64"
  [ "$size" -le "$LIMIT" ] || { echo "device_check.sh: the bundle is over 64 MiB" >&2; exit 1; }
}

# The envs' Python: the build's interpreter and standard library (less its tests and GUI
# modules), with numpy and gymnasium from the venv, laid out as a prefix that is also a
# venv (bin/python, lib/python3.11/site-packages), so that CIP_VENV and PYTHONHOME can both
# name it.
bundle_python() {
  local prefix site stage
  prefix=$(.venv/bin/python -c 'import sys; print(sys.base_prefix)')
  site=.venv/lib/python3.11/site-packages
  stage=$(mktemp -d)
  mkdir -p "$stage/py/bin" "$stage/py/lib/python3.11/site-packages"
  cp "$prefix/bin/python3.11" "$stage/py/bin/python3.11"
  ln -s python3.11 "$stage/py/bin/python"
  tar -C "$prefix/lib" --exclude=__pycache__ --exclude=python3.11/site-packages --exclude=python3.11/test \
    --exclude=python3.11/idlelib --exclude=python3.11/tkinter --exclude=python3.11/turtledemo \
    --exclude=python3.11/ensurepip --exclude=python3.11/lib2to3 --exclude='python3.11/config-3.11*' \
    -cf - python3.11 | tar -C "$stage/py/lib" -xf -
  (cd "$site" && tar --exclude=__pycache__ --exclude=tests -cf - numpy numpy.libs numpy-*.dist-info gymnasium \
    gymnasium-*.dist-info cloudpickle cloudpickle-*.dist-info farama_notifications farama_notifications-*.dist-info \
    typing_extensions.py typing_extensions-*.dist-info) | tar -C "$stage/py/lib/python3.11/site-packages" -xf -
  tar -C "$stage" -czf "$BUNDLE/python.tar.gz" py
  rm -rf "$stage"
}

# The binary, unpacked next to its libpython, and the envs' Python in $RUN/py.
unpack() {
  RUN=$(mktemp -d)
  gunzip -c "$BUNDLE/cip.gz" > "$RUN/cip"
  chmod +x "$RUN/cip"
  cp "$BUNDLE"/libpython* "$RUN/"
  tar -C "$RUN" -xzf "$BUNDLE/python.tar.gz"
}

# A command with the envs' Python: set for cip alone, not for the machine's own Python
# (CUDA's libraries and the PyTorch peers).
with_envs_python() {
  PYTHONHOME=$RUN/py CIP_VENV=$RUN/py "$@"
}

# A CIP run on cartpole_factors from its paper-scale config, on $1, for at most $2 seconds
# (the timeout ends it; its metrics rows stay), then the env steps/s and updates/s of its last
# burst of updates.
train() {
  local dir=$OUT/train
  with_envs_python timeout "$2" "$RUN/cip" train --config configs/cip_cartpole_factors.toml --set train.device="$1" \
    "${@:3}" --logdir "$dir" --force > "$OUT/train.txt" 2>&1 || [ $? -eq 124 ] || { cat "$OUT/train.txt"; return 1; }
  [ -s "$dir/metrics.jsonl" ] || { echo "device_check.sh: the run wrote no metrics row" >&2; cat "$OUT/train.txt"; return 1; }
  with_envs_python "$RUN/py/bin/python" -c 'import json, sys
r = [row for row in map(json.loads, open(sys.argv[1])) if "updates_per_s" in row][-1]
keys = ("env_steps", "updates", "env_steps_per_s", "updates_per_s")
print("%.0f env steps, %.0f updates: %.1f env steps/s, %.2f updates/s" % tuple(r[k] for k in keys))' "$dir/metrics.jsonl"
}

if [ "$DRY" = 1 ]; then
  build_bundle
  unpack
  trap 'rm -rf "$RUN"' EXIT
  # Here there is no driver: the link-only stub lets the binary load; nothing calls CUDA.
  ln -s "$ROOT/.cuda/stub/libcuda.so" "$RUN/libcuda.so.1"
  site=$(.venv-cuda/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  export LD_LIBRARY_PATH=$RUN:$site/nvidia/cu13/lib
  "$RUN/cip" bench parity --device cpu --size 2x4 | tail -1
  "$RUN/cip" bench rssm --device cpu --observe 4x5 --imagine 16x3 --rounds 1 | tail -1
  "$RUN/cip" bench world-model --device cpu --sizes 2x4 --steps 1 | tail -1
  "$RUN/cip" bench actor-critic --device cpu --sizes 2x4 --steps 1 | tail -1
  OUT=$RUN
  with_envs_python "$RUN/py/bin/python" -c 'import sys, numpy, gymnasium; assert sys.prefix == sys.argv[1], sys.prefix' "$RUN/py"
  train cpu 300 --set train.env_steps=600 --set train.prefill=300 --set train.update_every=150 --set train.updates=1 \
    --set train.batch=2 --set train.length=8 --set eval.every=100000 --set eval.episodes=1
  say "dry run passed: the bundle starts, runs its CPU paths, and trains through its own Python"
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
trained=$(train cuda 150) || status=1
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
echo "| cip train, cartpole_factors, paper scale, 150 s | ${trained:-failed} |"
echo "| peak GPU memory | ${peak:-?} MiB |"
exit $status
