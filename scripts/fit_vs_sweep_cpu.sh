#!/usr/bin/env bash
# The laptop-sized fit against its Sobol baseline on this machine's CPUs, in one run:
#   bash scripts/fit_vs_sweep_cpu.sh [OUT]     (default runs/fit_vs_sweep_cpu)
# the 4,096-configuration sweep of sweeps/pouring_14_cpu.toml on the C backend, then
# fits/pouring_cpu.toml (MJX on the CPU), each timed from process start to exit, then
# scripts/fit_vs_sweep.py's comparison into OUT/fit_vs_sweep.json.
set -euo pipefail
out=${1:-runs/fit_vs_sweep_cpu}
mkdir -p "$out"
now() { date +%s.%N; }
t0=$(now)
bioimp sweep sweeps/pouring_14_cpu.toml --out "$out/sweep" --backend mujoco --no-progress
t1=$(now)
bioimp fit fits/pouring_cpu.toml --out "$out/fit" --no-progress
t2=$(now)
python scripts/fit_vs_sweep.py "$out/sweep" "$out/fit" \
  --sweep-wall "$(python -c "print($t1 - $t0)")" --fit-wall "$(python -c "print($t2 - $t1)")" \
  --json "$out/fit_vs_sweep.json"
