"""Type stubs for the C++ replay engine (pe_ddpg._core).

The signatures are those the bindings declare (cpp/bindings.cpp), and each docstring is the summary line of the
binding's own, which ``help()`` shows in full; tests/test_buffer_docs.py keeps the two in agreement.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

_Shape = int | Sequence[int]

class Batch:
    """A sampled batch: fresh arrays, owned by the caller, whose leading dimension is the batch size."""

    @property
    def obs(self) -> npt.NDArray[np.float32]:
        """The observations, float32, of shape ``(batch_size, *obs_shape)``."""
    @property
    def act(self) -> npt.NDArray[np.float32]:
        """The actions, float32, of shape ``(batch_size, *act_shape)``."""
    @property
    def reward(self) -> npt.NDArray[np.float32]:
        """The rewards, float32, of shape ``(batch_size,)`` (for k-step transitions, each the discounted sum of k
        rewards)."""
    @property
    def next_obs(self) -> npt.NDArray[np.float32]:
        """The observations after each transition, float32, of shape ``(batch_size, *obs_shape)``."""
    @property
    def terminated(self) -> npt.NDArray[np.float32]:
        """1.0 where the episode terminated (the target does not bootstrap), 0.0 elsewhere; float32."""
    @property
    def steps(self) -> npt.NDArray[np.float32]:
        """The environment steps each reward sums, k: the bootstrap from ``next_obs`` is discounted by
        ``gamma ** k`` (1.0 for one-step transitions; whole numbers, exact in float32)."""
    @property
    def weights(self) -> npt.NDArray[np.float32]:
        """The importance-sampling weights, float32, each in ``[0, 1]``; all 1.0 for a uniform buffer or
        ``beta = 0``."""
    @property
    def indices(self) -> npt.NDArray[np.int64]:
        """The slots the transitions came from, int64: pass them to ``update_priorities``."""
    @property
    def generations(self) -> npt.NDArray[np.int64]:
        """How many times each sampled slot had been written when it was sampled, int64: pass them to
        ``update_priorities`` so that an overwritten slot keeps its new priority."""
    def __len__(self) -> int:
        """The batch size."""

class _Buffer:
    def add(
        self, obs: npt.ArrayLike, act: npt.ArrayLike, reward: npt.ArrayLike, next_obs: npt.ArrayLike,
        terminated: npt.ArrayLike, steps: npt.ArrayLike | None = None,
    ) -> int:
        """Store one transition and return its slot."""
    def extend(
        self, obs: npt.ArrayLike, act: npt.ArrayLike, reward: npt.ArrayLike, next_obs: npt.ArrayLike,
        terminated: npt.ArrayLike, steps: npt.ArrayLike | None = None,
    ) -> npt.NDArray[np.int64]:
        """Store a batch of transitions, in order, and return their slots."""
    def sample(self, batch_size: int, beta: float = 0.4) -> Batch:
        """Draw ``batch_size`` transitions, with replacement."""
    def update_priorities(
        self, indices: npt.ArrayLike, priorities: npt.ArrayLike, generations: npt.ArrayLike | None = None
    ) -> None:
        """Set the priorities of sampled slots from their TD errors."""
    def __len__(self) -> int:
        """The number of transitions stored, at most ``capacity``."""
    @property
    def capacity(self) -> int:
        """The most transitions the buffer holds, fixed at construction."""
    @property
    def obs_shape(self) -> tuple[int, ...]:
        """The shape of one observation, as a tuple of ints (``()`` for a scalar)."""
    @property
    def act_shape(self) -> tuple[int, ...]:
        """The shape of one action, as a tuple of ints (``()`` for a scalar)."""
    def _export_state(self) -> dict[str, Any]: ...
    def _restore_state(self, state: dict[str, Any]) -> None: ...

class PrioritizedReplayBuffer(_Buffer):
    """The engine of proportional prioritized replay; pe_ddpg.PrioritizedReplayBuffer adds saving, loading and
    pickling."""

    def __init__(
        self,
        capacity: int,
        obs_shape: _Shape,
        act_shape: _Shape,
        *,
        alpha: float = 0.6,
        eps: float = 1e-6,
        min_priority: float = 0.0,
        seed: int | None = None,
    ) -> None:
        """An empty proportional prioritized buffer."""
    @property
    def alpha(self) -> float:
        """The prioritization exponent."""
    @property
    def eps(self) -> float:
        """What is added to ``|delta|`` before the exponent."""
    @property
    def min_priority(self) -> float:
        """0: ``p = (|delta| + eps) ** alpha``; above 0: ``p = max(|delta| + eps, min_priority) ** alpha`` (LAP)."""
    @property
    def max_priority(self) -> float:
        """The largest ``|delta|`` passed to update_priorities so far, at least 1: a new transition's priority is
        computed from it."""
    @property
    def total_priority(self) -> float:
        """The root of the sum tree: the sum of every stored priority."""
    @property
    def min_stored_priority(self) -> float:
        """The smallest positive stored priority (inf when there is none): what normalizes the weights."""
    def sample_at(self, positions: npt.ArrayLike, beta: float = 0.4) -> Batch:
        """The transitions at given positions of the sampling distribution, instead of drawn ones."""
    def priorities(self, indices: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
        """The stored priorities ``p`` of some slots."""

class RankPrioritizedReplayBuffer(_Buffer):
    """The engine of rank-based prioritized replay; pe_ddpg.RankPrioritizedReplayBuffer adds saving, loading and
    pickling."""

    def __init__(
        self,
        capacity: int,
        obs_shape: _Shape,
        act_shape: _Shape,
        *,
        alpha: float = 0.7,
        seed: int | None = None,
    ) -> None:
        """An empty rank-based prioritized buffer."""
    @property
    def alpha(self) -> float:
        """The exponent of the ranks."""
    @property
    def max_priority(self) -> float:
        """The largest ``|delta|`` passed to update_priorities so far, at least 1: what a new transition gets,
        which ranks it first."""
    def priorities(self, indices: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
        """The stored ``|delta|`` of some slots: the keys the ranks sort."""
    def ranks(self, indices: npt.ArrayLike | None = None) -> npt.NDArray[np.int64]:
        """The ranks of some slots: 1 for the largest ``|delta|``; of equal ones, the one set last ranks first."""

class ReplayBuffer(_Buffer):
    """The engine of uniform replay; pe_ddpg.ReplayBuffer adds saving, loading and pickling."""

    def __init__(self, capacity: int, obs_shape: _Shape, act_shape: _Shape, *, seed: int | None = None) -> None:
        """An empty uniform buffer."""
    def sample_at(self, positions: npt.ArrayLike, beta: float = 0.4) -> Batch:
        """The transitions at given positions of the sampling distribution, instead of drawn ones."""

def precise_wait(seconds: float, spin: float) -> float:
    """Wait ``seconds`` from the call, precisely, without the GIL."""

def lock_memory() -> int:
    """Lock every page of the process in RAM, now and as it maps more."""

def unlock_memory() -> int:
    """Undo :func:`lock_memory` (munlockall)."""
