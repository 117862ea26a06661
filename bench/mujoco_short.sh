#!/usr/bin/env bash
# Reduced-budget SAC runs on every MuJoCo family (the README's "learning at a reduced budget"
# figures): 4000 env steps per task (1000 random, 3000 updates), CPU preset otherwise.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/gentle_mujoco_short}
for fam in cheetah_vel cheetah_dir hopper_params walker_params ant_dir; do
  start=$(date +%s)
  python collect.py --env "$fam" --steps 4000 --kinds expert --n-trajectories 2 \
    --data-dir "$out" > "$out.$fam.log" 2>&1
  echo "$fam: $(( $(date +%s) - start )) s; $(grep '^\[collect\] step' "$out.$fam.log")"
done
