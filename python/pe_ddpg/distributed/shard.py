"""A replay shard: one of the engine's buffers, inside a Ray actor.

Ray runs an actor's calls one at a time, in the order each caller sent them,
so the shard needs no locks: actors insert chunks, the learner samples at the
positions it chose (:mod:`pe_ddpg.distributed.learner` stratifies over all
shards together) and sends its priority updates with its next request.

Every shard process has an incarnation, drawn when it starts. A shard that Ray
restarted has a new one: the learner sees it, drops the priority updates meant
for the old one, and gives the shard its buffer from the last checkpoint
(:meth:`ReplayShard.start`); chunks that actors sent to the new process
before that are kept and added after it.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass

import numpy as np

from ..buffers import AnyBuffer, PrioritizedReplayBuffer, RankPrioritizedReplayBuffer, ReplayBuffer, make_buffer
from ..config import Config, ConfigError

__all__ = ["Chunk", "PriorityUpdate", "ReplayShard", "ShardBatch", "ShardStatus", "shard_capacity"]

Buffer = PrioritizedReplayBuffer | ReplayBuffer


def shard_buffer(buffer: AnyBuffer) -> Buffer:
    """``buffer`` as a shard's: a rank-based one cannot be sampled across shards (Config refuses it with actors)."""
    if isinstance(buffer, RankPrioritizedReplayBuffer):
        raise ConfigError("a rank-based buffer cannot be a replay shard")
    return buffer


def shard_capacity(config: Config, index: int) -> int:
    """Shard ``index``'s part of buffer_size: equal parts, the first ones one slot larger when it does not divide."""
    return config.buffer_size // config.shards + (1 if index < config.buffer_size % config.shards else 0)


@dataclass(frozen=True)
class Chunk:
    """Transitions from one actor, with the initial priorities its critic gave them (None for DDPG)."""

    obs: np.ndarray
    act: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    steps: np.ndarray
    td_errors: np.ndarray | None

    def __len__(self) -> int:
        return len(self.reward)


@dataclass(frozen=True)
class ShardStatus:
    """What the learner needs to know of a shard to stratify over all of them."""

    index: int
    incarnation: str
    started: bool
    """False until the driver has given this incarnation its buffer (:meth:`ReplayShard.start`)."""
    size: int
    total: float
    """The sampling mass: the sum of the priorities (prioritized), or the number of transitions (uniform)."""
    min_stored_priority: float
    """The smallest positive priority (inf when none; 1 for a uniform shard)."""


@dataclass(frozen=True)
class PriorityUpdate:
    """New priorities for slots that one incarnation of a shard returned."""

    incarnation: str
    indices: np.ndarray
    td_errors: np.ndarray
    generations: np.ndarray


@dataclass(frozen=True)
class ShardBatch:
    """The transitions at the requested positions, with what global importance weights need."""

    status: ShardStatus
    obs: np.ndarray
    act: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    steps: np.ndarray
    indices: np.ndarray
    generations: np.ndarray
    priorities: np.ndarray
    """The stored priorities of the sampled slots (float64; ones for a uniform shard)."""


class ReplayShard:
    """One shard of the replay: a prioritized (PE-DDPG) or uniform (DDPG) buffer of its part of the capacity."""

    def __init__(self, index: int, config: Config, obs_dim: int, act_dim: int, seed: int) -> None:
        self.index = index
        self.incarnation = uuid.uuid4().hex
        self._buffer = shard_buffer(make_buffer(config, obs_dim, act_dim, seed, capacity=shard_capacity(config, index)))
        # Chunks received before start(); None once started.
        self._early: list[Chunk] | None = []

    def start(self, saved: Buffer | None) -> ShardStatus:
        """Begin serving: with ``saved`` (a checkpoint's buffer for this shard) in place of the empty buffer; then
        the chunks received so far are added."""
        if saved is not None:
            self._buffer = saved
        early, self._early = self._early or [], None
        for chunk in early:
            self._add(chunk)
        return self.status()

    def insert(self, chunk: Chunk) -> ShardStatus:
        if self._early is not None:
            self._early.append(chunk)
        else:
            self._add(chunk)
        return self.status()

    def sample(self, positions: np.ndarray, update: PriorityUpdate | None) -> ShardBatch:
        """Apply ``update`` (if it is for this incarnation), then return the transitions at ``positions``.

        The importance weights are the learner's to compute, over all shards: the batch carries the priorities.
        """
        if update is not None and update.incarnation == self.incarnation:
            self._buffer.update_priorities(update.indices, update.td_errors, generations=update.generations)
        batch = self._buffer.sample_at(positions, beta=0.0)
        if isinstance(self._buffer, PrioritizedReplayBuffer):
            priorities = self._buffer.priorities(batch.indices)
        else:
            priorities = np.ones(len(batch))
        return ShardBatch(self.status(), batch.obs, batch.act, batch.reward, batch.next_obs, batch.terminated,
                          batch.steps, batch.indices, batch.generations, priorities)

    def status(self) -> ShardStatus:
        size = len(self._buffer)
        if isinstance(self._buffer, PrioritizedReplayBuffer):
            total, minimum = self._buffer.total_priority, self._buffer.min_stored_priority
        else:
            total, minimum = float(size), 1.0
        return ShardStatus(self.index, self.incarnation, self._early is None, size, total, minimum)

    def snapshot(self) -> Buffer:
        """The whole buffer (Ray pickles it through the engine's state: arrays, not objects)."""
        return self._buffer

    def _add(self, chunk: Chunk) -> None:
        slots = self._buffer.extend(chunk.obs, chunk.act, chunk.reward, chunk.next_obs, chunk.terminated, chunk.steps)
        if chunk.td_errors is not None:
            self._buffer.update_priorities(slots, chunk.td_errors)
