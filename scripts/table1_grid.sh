#!/usr/bin/env bash
# The grid behind RESULTS.md's state-mode table, one run at a time, from a copy of the binary
# and of envs_py in GRID (default ~/cip-grid), so that the checkout can be rebuilt meanwhile:
#   1. sac on dmc_state/cartpole_swingup to 100k env steps, seeds 0-2;
#   2. sac and cip_sac on dmc_state/cheetah_run and gym/HalfCheetah-v5 to 300k, seeds 0-2;
#   3. the "w/o Aug" and "w/o Emp" rows of CIP's Table 1 on dmc_state/cheetah_run, seeds 0-2.
# Table 1 with its ablation rows: `cip report sweeps/main sweeps/no_aug sweeps/no_emp --baseline sac`.
# Ctrl-C checkpoints every run; launching the script again continues where it stopped
# (`--fresh-binary` first replaces the grid's copy with this checkout's build).
set -euo pipefail
cd "$(dirname "$0")/.."
GRID=${GRID:-$HOME/cip-grid}
if [ ! -x "$GRID/cip" ] || [ "${1:-}" = "--fresh-binary" ]; then
  mkdir -p "$GRID/configs"
  # A new name, then a rename: runs in progress keep the binary they started with.
  cp target/release/cip "$GRID/cip.new" && mv "$GRID/cip.new" "$GRID/cip"
  rm -rf "$GRID/envs_py" && cp -r envs_py "$GRID/envs_py"
  cp -r configs/state "$GRID/configs/"
fi
export CIP_VENV=${CIP_VENV:-$PWD/.venv}
cd "$GRID"
preset=configs/state/table1.toml
# One run at a time: on the 2-core machine a run forks its twin critics over both cores, and
# two runs side by side each ran their updates at a third of the speed. SAC on cheetah_run
# made 90 env steps/s alone against 61 for two together; CIP-SAC 55 alone against 52.
sweep() { ./cip sweep --config "$preset" --seeds 0-2 --jobs 1 "$@"; }
sweep --set agent=sac --grid env.task=dmc_state/cartpole_swingup --out sweeps/cartpole
sweep --grid agent=sac,cip_sac --grid env.task=dmc_state/cheetah_run,gym/HalfCheetah-v5 --out sweeps/main
sweep --set agent=cip_sac --set env.task=dmc_state/cheetah_run --set cip.augment=false --out sweeps/no_aug
sweep --set agent=cip_sac --set env.task=dmc_state/cheetah_run --set cip.empowerment=false --out sweeps/no_emp
