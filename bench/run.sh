#!/usr/bin/env bash
# The benchmarks in one command: sets up the peers' venv (the first time, or
# when bench/requirements.txt changed), installs pe_ddpg from this tree, makes
# TorchRL's C++ trees loadable beside the pinned torch, and runs the suites.
#
#   bash bench/run.sh                 # everything (the full replay benchmark: a few minutes)
#   bash bench/run.sh --quick         # everything, quick (the replay part: under a minute once set up)
#   bash bench/run.sh replay [OPTS]   # one suite; OPTS as in: python bench/replay_bench.py --help
#   bash bench/run.sh export [OPTS]   # one action's latency: the agent, TorchScript, ONNX Runtime (under a minute)
#   bash bench/run.sh sb3 [OPTS]      # pe_ddpg.sb3 in Stable-Baselines3 (about 30 minutes; not part of "all")
#   bash bench/run.sh distributed [OPTS]  # Ape-X on Ray (issue 10; about 20 minutes; not part of "all")
#   bash bench/run.sh soak [OPTS]         # Ape-X under faults on a 3-node local cluster (issue 25; 30 minutes)
#   bash bench/run.sh realtime [OPTS]     # real-time control (issues 24, 36): the bars (5 minutes), the comparison
#                                         # (about 2.5 hours, resumable), beside a busy process and the spikes
#                                         # (about 20 minutes, SCHED_FIFO: root or RLIMIT_RTPRIO); not part of "all"
#
# Environment: VENV (default .venv-bench), PYTHON (the interpreter that makes the venv, default python3).
# torch stays pinned to 2.13.0 by requirements/cpu.txt: on this machine that is a local CPU wheel,
# while an unpinned torch would download a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

suite=all
case "${1:-}" in
  replay | training | export | sb3 | distributed | realtime | soak | all) suite=$1; shift ;;
esac

VENV=${VENV:-.venv-bench}
PY="$VENV/bin/python"
if [[ ! -x $PY ]]; then
  "${PYTHON:-python3}" -m venv "$VENV"
fi
stamp="$VENV/.bench-requirements"
if ! cat requirements/cpu.txt bench/requirements.txt | cmp -s - "$stamp"; then
  "$PY" -m pip install -q -c requirements/cpu.txt torch
  "$PY" -m pip install -q -c requirements/cpu.txt -r bench/requirements.txt
  cat requirements/cpu.txt bench/requirements.txt > "$stamp"
fi
# pe_ddpg as this tree has it, rebuilt on every run (seconds when the C++ is unchanged), in its own
# build folder so that it never touches the development venv's build/.
"$PY" -m pip install -q -c requirements/cpu.txt --force-reinstall --no-deps \
  --config-settings=build-dir='build/bench-{wheel_tag}' .
# TorchRL's prebuilt C++ part may not load beside torch 2.13.0: compile its sources once (cached).
"$PY" bench/torchrl_ext.py >&2

if [[ $suite == replay || $suite == all ]]; then
  "$PY" bench/replay_bench.py "$@"
fi
if [[ $suite == training || $suite == all ]]; then
  "$PY" bench/training_bench.py "$@"
fi
if [[ $suite == export || $suite == all ]]; then
  "$PY" bench/export_bench.py "$@"
fi
if [[ $suite == sb3 ]]; then
  "$PY" bench/sb3_bench.py "$@"
fi
if [[ $suite == distributed ]]; then
  "$PY" bench/distributed_bench.py "$@"
fi
if [[ $suite == soak ]]; then
  "$PY" bench/soak.py "$@"
fi
if [[ $suite == realtime ]]; then
  "$PY" bench/realtime_bench.py "$@"
fi
