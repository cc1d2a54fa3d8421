"""PERTD3, Stable-Baselines3's TD3 on pe_ddpg's prioritized replay, with SB3's own callbacks.

    pip install 'pe-ddpg[sb3]'
    python examples/sb3_callbacks.py --steps 20000 --out runs/pertd3

EvalCallback evaluates the deterministic policy every --eval-every steps and keeps the best model;
CheckpointCallback saves the model and its prioritized replay buffer as often. Both are SB3's, unchanged.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
from pe_ddpg.sb3 import PERTD3
from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

parser = argparse.ArgumentParser(description="PERTD3 on Pendulum-v1 with SB3's evaluation and checkpoint callbacks")
parser.add_argument("--steps", type=int, default=20_000, help="environment steps (default: %(default)s)")
parser.add_argument("--eval-every", type=int, default=2_000, help="steps between evaluations and checkpoints")
parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
parser.add_argument("--out", type=Path, default=Path("runs/pertd3"), help="folder for models and evaluations")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

# Every TD3 argument works as with `from stable_baselines3 import TD3`; alpha and beta_start are PER's.
model = PERTD3("MlpPolicy", "Pendulum-v1", alpha=0.6, beta_start=0.4, buffer_size=200_000, seed=args.seed)
callbacks = CallbackList([
    # The replay buffer too: resuming without it would start learning from an empty buffer.
    CheckpointCallback(save_freq=args.eval_every, save_path=str(args.out / "checkpoints"), name_prefix="pertd3",
                       save_replay_buffer=True),
    # Its own instance of the task, wrapped in Monitor so that SB3 reads the episodes' returns.
    EvalCallback(Monitor(gym.make("Pendulum-v1")), eval_freq=args.eval_every, n_eval_episodes=args.eval_episodes,
                 best_model_save_path=str(args.out), log_path=str(args.out), deterministic=True),
])
model.learn(args.steps, callback=callbacks)

# The best model EvalCallback kept loads as any SB3 model does; its buffer is in the checkpoints.
best = PERTD3.load(args.out / "best_model")
mean, std = evaluate_policy(best, Monitor(gym.make("Pendulum-v1")), n_eval_episodes=args.eval_episodes)
print(f"best model: mean return {mean:.1f} +- {std:.1f} over {args.eval_episodes} episodes; "
      f"checkpoints in {args.out / 'checkpoints'}")
