#!/usr/bin/env bash
# Issue 12's study: does prioritization help TD3 on MuJoCo, which variant, how sure are we?
# Resumable: rerunning skips finished runs and continues interrupted ones.
# Cost, measured: a 100k-step run takes 13 to 28 minutes on one core of this 2-core machine
# (Hopper-v5 and InvertedDoublePendulum-v5 the fastest, HalfCheetah-v5 the slowest; a TD3 update
# takes about 10 ms; slower while other jobs run), so 2 workers finish a run every 7 to 14 minutes:
# the 60 runs of the first command about 9 hours, the 5 of the second about 40 minutes, the 15 of
# the third about 2.5 hours.
set -euo pipefail
cd "$(dirname "$0")/.."
PE_DDPG=${PE_DDPG:-.venv/bin/pe-ddpg}
WORKERS=${WORKERS:-2}
TASKS=InvertedDoublePendulum-v5,Hopper-v5,HalfCheetah-v5

# The variants the issue requires (60 runs).
"$PE_DDPG" study --out results/beyond --preset mujoco --tasks "$TASKS" --algos td3,pe-td3 \
  --prioritizations proportional,rank,lap --seeds 5 --steps 100000 --workers "$WORKERS" --quiet
# The check of our TD3 against Stable-Baselines3's on Hopper-v5 (docs/results/mujoco.md): the one
# difference of settings left between the two, the output layers' initialization, set to theirs.
"$PE_DDPG" study --out results/beyond/final-layer-fan-in --preset mujoco --tasks Hopper-v5 --algos td3 \
  --set final_layer_init=fan_in --seeds 5 --steps 100000 --workers "$WORKERS" --quiet
# PAL added to the first study's folder (15 more runs; the finished ones are skipped and the
# report is rebuilt with PAL in it).
"$PE_DDPG" study --out results/beyond --preset mujoco --tasks "$TASKS" --algos td3,pe-td3 \
  --prioritizations proportional,rank,lap,pal --seeds 5 --steps 100000 --workers "$WORKERS" --quiet
