"""What both training loops share: the beta schedule and the per-episode statistics of episodes.csv.

The single-process loop (:mod:`pe_ddpg.loop`) and the distributed learner
(:mod:`pe_ddpg.distributed`) anneal beta over the same planned steps and write
the same columns, so their runs read and compare alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .agent import UpdateResult
from .config import Config

__all__ = ["BetaSchedule", "UpdateStats", "episode_record"]


@dataclass(frozen=True)
class BetaSchedule:
    """Schaul et al.: beta rises linearly from beta_start to 1 over the planned environment steps."""

    beta_start: float
    planned_steps: int

    @classmethod
    def of_run(cls, config: Config, steps_per_episode: int) -> BetaSchedule:
        """Over the run's step budget, or its episodes at their longest."""
        planned = config.steps if config.steps is not None else config.episodes * steps_per_episode
        return cls(config.beta_start, planned)

    def __call__(self, total_steps: int) -> float:
        return self.beta_start + (1.0 - self.beta_start) * min(1.0, total_steps / self.planned_steps)


@dataclass
class UpdateStats:
    """Running sums over the updates of one episode (or, with several actors, since the last recorded episode)."""

    updates: int = 0
    actor_updates: int = 0
    td_count: int = 0
    td_abs_sum: float = 0.0
    td_square_sum: float = 0.0
    critic_loss_sum: float = 0.0
    actor_loss_sum: float = 0.0
    beta: float = math.nan

    def record(self, update: UpdateResult, beta: float) -> None:
        magnitudes = np.abs(update.td_errors, dtype=np.float64)
        self.updates += 1
        self.td_count += magnitudes.size
        self.td_abs_sum += float(magnitudes.sum())
        self.td_square_sum += float(np.dot(magnitudes, magnitudes))
        self.critic_loss_sum += update.critic_loss
        if update.actor_loss is not None:
            self.actor_updates += 1
            self.actor_loss_sum += update.actor_loss
        self.beta = beta


def episode_record(episode: int, episode_return: float, steps: int, total_steps: int, wall_seconds: float,
                   updates: UpdateStats) -> dict[str, float]:
    """One row of episodes.csv (the columns of :data:`pe_ddpg.run_folder.EPISODE_COLUMNS`)."""
    mean = updates.td_abs_sum / updates.td_count if updates.td_count else math.nan
    variance = updates.td_square_sum / updates.td_count - mean * mean if updates.td_count else math.nan
    per_update = 1.0 / updates.updates if updates.updates else math.nan
    return {
        "episode": episode,
        "return": episode_return,
        "steps": steps,
        "total_steps": total_steps,
        "wall_seconds": wall_seconds,
        "td_abs_sum": updates.td_abs_sum,
        "td_abs_std": math.sqrt(max(variance, 0.0)) if updates.td_count else math.nan,
        "critic_loss": updates.critic_loss_sum * per_update,
        "actor_loss": updates.actor_loss_sum * (1.0 / updates.actor_updates) if updates.actor_updates else math.nan,
        "beta": updates.beta,
    }
