#!/usr/bin/env bash
# The studies behind results/ and docs/results/reproduction.md, in the order they were run.
# Resumable: rerunning skips finished runs and continues interrupted ones.
# On a 2-core machine the first five studies take about 3 hours; issue 13's runs below
# about 9 more (about 280 runs of 100 to 500 episodes).
set -euo pipefail
cd "$(dirname "$0")/.."
PE_DDPG=${PE_DDPG:-.venv/bin/pe-ddpg}
WORKERS=${WORKERS:-2}

"$PE_DDPG" reproduce --out results/thesis --preset thesis --seeds 5 --episodes 500 --workers "$WORKERS" --quiet
"$PE_DDPG" reproduce --out results/default --preset default --seeds 5 --episodes 500 --workers "$WORKERS" --quiet
"$PE_DDPG" reproduce --out results/thesis-tau1e-3 --preset thesis --set tau=1e-3 --seeds 5 --episodes 500 \
  --workers "$WORKERS" --quiet
"$PE_DDPG" reproduce --out results/thesis-batch-weights --preset thesis --set weight_normalization=batch \
  --algos pe-ddpg --seeds 4 --episodes 500 --workers "$WORKERS" --quiet
"$PE_DDPG" reproduce --out results/thesis-tau1e-3-batch-weights --preset thesis --set tau=1e-3 \
  --set weight_normalization=batch --algos pe-ddpg --seeds 4 --episodes 500 --workers "$WORKERS" --quiet

# Issue 13: the thesis's 20 seeds where the question is open, and Figures 5.4 and 5.5.
# 1. The default preset's early lead, 20 seeds x 100 episodes (a new folder: beta is
#    annealed over the planned episodes, so PE-DDPG's first 100 of a 500-episode run differ).
"$PE_DDPG" reproduce --out results/default-100ep --preset default --seeds 20 --episodes 100 --workers "$WORKERS" --quiet
# 2. tau 1e-3 with minibatch-normalized weights, 20 seeds x 500 episodes. A DDPG run does
#    not read weight_normalization (its weights are all 1), so results/thesis-tau1e-3's DDPG
#    runs are extended to 20 seeds there and linked, not rerun; that folder's own report
#    stays the 5-seed comparison of both algorithms.
"$PE_DDPG" reproduce --out results/thesis-tau1e-3 --preset thesis --set tau=1e-3 --algos ddpg --seeds 20 \
  --episodes 500 --workers "$WORKERS" --quiet
"$PE_DDPG" reproduce --out results/thesis-tau1e-3 --preset thesis --set tau=1e-3 --seeds 5 --episodes 500 \
  --workers "$WORKERS" --quiet
"$PE_DDPG" reproduce --out results/thesis-tau1e-3-batch-weights --preset thesis --set tau=1e-3 \
  --set weight_normalization=batch --seeds 20 --episodes 500 --reuse results/thesis-tau1e-3 --workers "$WORKERS" --quiet
# 3. Figures 5.4 (buffer sizes at minibatch 32) and 5.5 (minibatch sizes at buffer 10,000),
#    PE-DDPG in the setting of item 2, 5 seeds x 300 episodes.
"$PE_DDPG" sweep --out results/sweep-buffer_size --preset thesis --set tau=1e-3 --set weight_normalization=batch \
  --set batch_size=32 --param buffer_size --values 1000,10000,100000,1000000 --seeds 5 --episodes 300 \
  --workers "$WORKERS" --quiet
"$PE_DDPG" sweep --out results/sweep-batch_size --preset thesis --set tau=1e-3 --set weight_normalization=batch \
  --param batch_size --values 16,32,64,128,256 --seeds 5 --episodes 300 --workers "$WORKERS" --quiet
