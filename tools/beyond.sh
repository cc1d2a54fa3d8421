#!/usr/bin/env bash
# Issue 12's study: does prioritization help TD3 on MuJoCo, which variant, how sure are we?
# Resumable: rerunning skips finished runs and continues interrupted ones.
# Cost, estimated from a 3000-step Hopper-v5 run of pe-td3 (mujoco preset) on this
# 2-core machine: about 110 environment steps per second per worker under load, 250 to 300
# on a quiet core, so a 100k-step run takes 6 to 15 minutes and the 75 runs below about
# 4 to 9 hours on 2 workers (the first 60 about 3 to 7.5).
set -euo pipefail
cd "$(dirname "$0")/.."
PE_DDPG=${PE_DDPG:-.venv/bin/pe-ddpg}
WORKERS=${WORKERS:-2}

# First the variants the issue requires (60 runs), then PAL added to the same folder
# (15 more; the finished runs are skipped and the report is rebuilt with PAL in it).
"$PE_DDPG" study --out results/beyond --preset mujoco \
  --tasks InvertedDoublePendulum-v5,Hopper-v5,HalfCheetah-v5 --algos td3,pe-td3 \
  --prioritizations proportional,rank,lap --seeds 5 --steps 100000 --workers "$WORKERS" --quiet
"$PE_DDPG" study --out results/beyond --preset mujoco \
  --tasks InvertedDoublePendulum-v5,Hopper-v5,HalfCheetah-v5 --algos td3,pe-td3 \
  --prioritizations proportional,rank,lap,pal --seeds 5 --steps 100000 --workers "$WORKERS" --quiet
