#!/usr/bin/env bash
# Everything ifactor-cip needs on a fresh Debian machine, idempotently:
#   1. headless GL libraries (libegl1, libgl1-mesa-dri, libosmesa6) and the plots' font
#      (fonts-dejavu-core) via apt-get, where missing
#   2. the Python venv .venv/ from the pinned lock envs_py/requirements.lock
#   3. the distractor video cache videos/cache/
#   4. the release build of `cip`
# Each step is skipped when it is already done. Run from anywhere.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
say() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }

# -- 1. system packages --------------------------------------------------------------------
need=()
for pkg in libegl1 libgl1-mesa-dri libosmesa6 fonts-dejavu-core; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
PY=${PYTHON:-python3}
command -v "$PY" >/dev/null || need+=(python3 python3-venv python3-dev)
if command -v "$PY" >/dev/null; then
  "$PY" -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
  # pyo3 embeds the interpreter: it links against libpython's shared library.
  "$PY" - <<'PYEOF' || need+=(python3-dev)
import os, sysconfig, sys
lib = os.path.join(sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("LDLIBRARY"))
sys.exit(0 if lib.endswith(".so") and os.path.exists(lib) else 1)
PYEOF
fi
if [ ${#need[@]} -gt 0 ]; then
  say "installing ${need[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
command -v cargo >/dev/null || { echo "cargo not found: install Rust with rustup (https://rustup.rs)" >&2; exit 1; }

# -- 2. python venv from the lock -------------------------------------------------------------
LOCK=envs_py/requirements.lock
STAMP=.venv/.lock.sha256
want=$(sha256sum "$LOCK" | cut -d' ' -f1)
if [ ! -x .venv/bin/python ] || [ "$(cat "$STAMP" 2>/dev/null)" != "$want" ]; then
  say "creating .venv from $LOCK"
  [ -x .venv/bin/python ] || "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install -q --disable-pip-version-check -r "$LOCK"
  echo "$want" > "$STAMP"
fi

# -- 3. video cache -------------------------------------------------------------------------
.venv/bin/python -m envs_py.videos --fill-cache >/dev/null

# -- 4. release build ---------------------------------------------------------------------
export PYO3_PYTHON=$ROOT/.venv/bin/python
cargo build --release --quiet
say "ready: $ROOT/target/release/cip"
