"""Train PE-DDPG on a plant that does not wait, then export its policy to ONNX for a controller without torch.

    pip install 'pe-ddpg[export]'
    python examples/realtime_train_export.py --episodes 20 --out runs/realtime --policy policy.onnx
    python examples/onnx_control_loop.py policy.onnx --hz 100

The plant is Pendulum-v1 integrating over the control period (100 Hz by default, 1000-step episodes of 10 s):
it steps on a fixed grid of wall time with the action in force, whether or not the agent has decided, while a
learner thread updates from the same replay. onnx_control_loop.py then runs the exported policy alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pe_ddpg
from pe_ddpg.export import export_policy

parser = argparse.ArgumentParser(description="real-time training on Pendulum-v1, then an ONNX export of the policy")
parser.add_argument("--episodes", type=int, default=20, help="training episodes (default: %(default)s)")
parser.add_argument("--period", type=float, default=0.01, help="seconds per control step (default: %(default)s)")
parser.add_argument("--episode-steps", type=int, default=None,
                    help="steps per episode (default: the task's 10 s of plant time at this period)")
parser.add_argument("--learning-starts", type=int, default=1_000, help="random steps before the learner starts")
parser.add_argument("--out", type=Path, default=Path("runs/realtime"), help="the run folder, which must be new")
parser.add_argument("--policy", type=Path, default=Path("policy.onnx"), help="where the ONNX model goes")
args = parser.parse_args()

config = pe_ddpg.preset("default", realtime=args.period, episodes=args.episodes, max_episode_steps=args.episode_steps,
                        random_steps=args.learning_starts, learning_starts=args.learning_starts)
result = pe_ddpg.train(config, out=args.out)
timing = result.metrics
# Timing is part of the result: a controller that kept its period 99% of the time is not one that always did.
print(f"trained {len(result.episodes)} episodes in {result.run_dir}: last return {result.returns[-1]:.1f}; "
      f"achieved period median {timing['period_median_ms']:.3f} ms, p99 {timing['period_p99_ms']:.3f} ms; "
      f"{timing['late_steps']:.0f} late steps; {timing['updates']:.0f} learner updates")

# The actor alone, taking the plant's raw observations and giving its actions in the task's own units.
export_policy(result.agent, result.config, args.policy, format="onnx")
print(f"policy written to {args.policy}")
