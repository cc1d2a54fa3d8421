"""A replay shard: one of the engine's buffers, inside a Ray actor.

Ray runs an actor's calls one at a time, in the order each caller sent them,
so the shard needs no locks: the driver inserts the actors' chunks
(:mod:`pe_ddpg.distributed.routing`), the learner samples at the positions it
chose (:mod:`pe_ddpg.distributed.learner` stratifies over all shards together)
and sends its priority updates with its next request.

Every shard process has an incarnation, drawn when it starts. A shard that Ray
restarted has a new one: the learner sees it, drops the priority updates meant
for the old one, and gives the shard its buffer from the last checkpoint
(:meth:`ReplayShard.start`); chunks sent to the new process before that are
kept and added after it. A shard counts the transitions its buffer has taken
since the run began (``added``, carried over in checkpoints): those it does
not hold were overwritten, which is what lets the driver account for every
transition inserted.
"""

from __future__ import annotations

import dataclasses
import uuid
from dataclasses import dataclass

import numpy as np

from ..buffers import AnyBuffer, PrioritizedReplayBuffer, RankPrioritizedReplayBuffer, ReplayBuffer, make_buffer
from ..config import Config, ConfigError

__all__ = ["TRANSITION_FIELDS", "Chunk", "PriorityUpdate", "ReplayShard", "SavedShard", "ShardBatch", "ShardStatus",
           "Transitions", "shard_capacity"]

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
class Transitions:
    """Transitions as arrays, one row each: the fields of :class:`pe_ddpg.nstep.Transition`, in its order, which is
    the order of the buffers' ``add`` and ``extend``. Every chunk and batch that travels between the actors, the
    shards and the learner carries them as these fields."""

    obs: np.ndarray
    act: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    steps: np.ndarray

    def __len__(self) -> int:
        return len(self.reward)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The fields' arrays, in TRANSITION_FIELDS order (the buffers' ``extend`` takes them so)."""
        return tuple(getattr(self, name) for name in TRANSITION_FIELDS)


#: The names of :class:`Transitions`' fields, in order.
TRANSITION_FIELDS = tuple(field.name for field in dataclasses.fields(Transitions))


@dataclass(frozen=True)
class Chunk(Transitions):
    """Transitions from one actor, with the initial priorities its critic gave them (None for DDPG)."""

    td_errors: np.ndarray | None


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
    added: int
    """Transitions the buffer has taken since the run began, the restored buffer's included: those beyond
    ``size`` were overwritten."""
    restored: int
    """``added`` of the buffer this incarnation started from (0 for an empty one)."""


@dataclass(frozen=True)
class SavedShard:
    """A shard's buffer and its ``added`` count, as a checkpoint holds them."""

    buffer: Buffer
    added: int


@dataclass(frozen=True)
class PriorityUpdate:
    """New priorities for slots that one incarnation of a shard returned."""

    incarnation: str
    indices: np.ndarray
    td_errors: np.ndarray
    generations: np.ndarray


@dataclass(frozen=True)
class ShardBatch(Transitions):
    """The transitions at the requested positions, with what global importance weights need."""

    status: ShardStatus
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
        self._added = self._restored = 0
        # Chunks received before start(); None once started.
        self._early: list[Chunk] | None = []

    def start(self, saved: SavedShard | None) -> ShardStatus:
        """Begin serving: with ``saved`` (a checkpoint's buffer for this shard) in place of the empty buffer; then
        the chunks received so far are added."""
        if self._early is None:
            raise RuntimeError(f"replay shard {self.index} has started already")
        if saved is not None:
            self._buffer = shard_buffer(saved.buffer)
            self._added = self._restored = saved.added
        early, self._early = self._early, None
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
        return ShardBatch(**{name: getattr(batch, name) for name in TRANSITION_FIELDS}, status=self.status(),
                          indices=batch.indices, generations=batch.generations, priorities=priorities)

    def status(self) -> ShardStatus:
        size = len(self._buffer)
        if isinstance(self._buffer, PrioritizedReplayBuffer):
            total, minimum = self._buffer.total_priority, self._buffer.min_stored_priority
        else:
            total, minimum = float(size), 1.0
        return ShardStatus(self.index, self.incarnation, self._early is None, size, total, minimum, self._added,
                           self._restored)

    def snapshot(self) -> SavedShard:
        """The whole buffer and its count (Ray pickles the buffer through the engine's state: arrays, not
        objects). A shard that has not started yet (Ray restarted it; the driver has not given it its buffer back)
        refuses: its buffer is not the shard's."""
        if self._early is not None:
            raise RuntimeError(f"replay shard {self.index} has not started")
        return SavedShard(self._buffer, self._added)

    def node_id(self) -> str:
        """The Ray node this shard runs on (where placement put it)."""
        import ray  # a shard is plain Python outside Ray

        return str(ray.get_runtime_context().get_node_id())

    def _add(self, chunk: Chunk) -> None:
        slots = self._buffer.extend(*chunk.arrays())
        self._added += len(chunk)
        if chunk.td_errors is not None:
            self._buffer.update_priorities(slots, chunk.td_errors)
