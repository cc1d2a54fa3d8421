"""A task of your own: a gymnasium Env for your plant, registered, trained with pe_ddpg and evaluated.

    python examples/custom_task.py --episodes 30 --out runs/heater
    python examples/custom_task.py --episodes 30 --out runs/heater-rt --realtime 0.02   # driven as a real-time plant

The plant is a room with a heater: keep the temperature at a setpoint that changes every episode. Its dynamics are
per step and it has no `dt`, as a plant that steps as the world does: pe_ddpg cannot change its rate, and a
real-time run (--realtime PERIOD) drives it as it is, one step per period.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pe_ddpg


class Heater(gym.Env[np.ndarray, np.ndarray]):
    """Observation: the temperature and the setpoint, in degrees C; action: the heater's power, 0 to 2 kW."""

    LOSS = 0.05  # the fraction of the difference to the outside that leaks out per step
    GAIN = 1.0  # degrees per step that one kW adds
    OUTSIDE = 5.0

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-50.0, 100.0, shape=(2,), dtype=np.float32)
        # pe_ddpg needs bounded actions; it rescales them to [-1, 1] for its actor.
        self.action_space = gym.spaces.Box(0.0, 2.0, shape=(1,), dtype=np.float32)
        self.temperature = self.setpoint = 0.0

    def _observation(self) -> np.ndarray:
        return np.array([self.temperature, self.setpoint], dtype=np.float32)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)  # seeds self.np_random: pe_ddpg seeds every reset it makes from its run's seed
        self.temperature = float(self.np_random.uniform(5.0, 25.0))
        self.setpoint = float(self.np_random.uniform(15.0, 25.0))
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        power = float(np.clip(action[0], 0.0, 2.0))
        self.temperature += self.LOSS * (self.OUTSIDE - self.temperature) + self.GAIN * power
        error = self.temperature - self.setpoint
        reward = -(error**2) / 100.0 - 0.05 * power  # comfort first, then the energy bill
        # No termination: the room goes on; the time limit below truncates each episode.
        return self._observation(), reward, False, False, {}


# The time limit makes the episodes: pe_ddpg reads it (max_episode_steps overrides it). The entry point names this
# module, run as a script (__main__) or imported.
gym.register("Heater-v0", entry_point=f"{__name__}:Heater", max_episode_steps=100)


def thermostat(observation: np.ndarray) -> np.ndarray:
    """A baseline: full power below the setpoint, none above (in pe_ddpg's [-1, 1] action units)."""
    return np.array([1.0 if observation[0] < observation[1] else -1.0], dtype=np.float32)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="PE-DDPG on a heater task of one's own")
    parser.add_argument("--episodes", type=int, default=30, help="training episodes (default: %(default)s)")
    parser.add_argument("--learning-starts", type=int, default=500, help="random steps before the first update")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes of each evaluation")
    parser.add_argument("--realtime", type=float, default=None, help="seconds per step: train on a real-time plant")
    parser.add_argument("--out", type=Path, default=Path("runs/heater"), help="the run folder, which must be new")
    args = parser.parse_args()

    # Small networks suit a small task; eval_every writes evaluations.csv into the run folder as training goes.
    config = pe_ddpg.preset("default", env_id="Heater-v0", episodes=args.episodes, hidden_sizes=(64, 64),
                            random_steps=args.learning_starts, learning_starts=args.learning_starts,
                            eval_every=1000, eval_episodes=args.eval_episodes, realtime=args.realtime)
    result = pe_ddpg.train(config, out=args.out)

    # Evaluated again from the run folder, as any later script would (the id must be registered in it too:
    # an id "module:Heater-v0" makes gymnasium import `module` first, which is how `pe-ddpg evaluate` finds it).
    agent, saved = pe_ddpg.load_agent(result.run_dir)
    trained = pe_ddpg.evaluate(agent, saved, episodes=args.eval_episodes, seed=1)
    env = pe_ddpg.make_env(saved)  # the task as the agent sees it: actions in [-1, 1]
    baseline = []
    for episode in range(args.eval_episodes):
        observation, _ = env.reset(seed=1 if episode == 0 else None)  # the episodes evaluate() played
        total, done = 0.0, False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(thermostat(observation))
            total, done = total + float(reward), terminated or truncated
        baseline.append(total)
    env.close()
    print(f"{len(result.episodes)} episodes trained in {result.run_dir}; over {args.eval_episodes} episodes, "
          f"policy {trained.mean:.1f} +- {trained.std:.1f}, thermostat {np.mean(baseline):.1f}")
