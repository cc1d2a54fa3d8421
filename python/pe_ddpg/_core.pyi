"""Type stubs for the C++ replay engine (pe_ddpg._core)."""

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

_Shape = int | Sequence[int]
_Floats = float | npt.ArrayLike
_Ints = int | npt.ArrayLike

class Batch:
    """A sampled batch: fresh arrays, the leading dimension is the batch size."""

    @property
    def obs(self) -> npt.NDArray[np.float32]: ...
    @property
    def act(self) -> npt.NDArray[np.float32]: ...
    @property
    def reward(self) -> npt.NDArray[np.float32]: ...
    @property
    def next_obs(self) -> npt.NDArray[np.float32]: ...
    @property
    def terminated(self) -> npt.NDArray[np.float32]:
        """1.0 where the episode terminated (no bootstrap), 0.0 elsewhere."""
    @property
    def steps(self) -> npt.NDArray[np.float32]:
        """Environment steps each reward sums, k: the bootstrap from next_obs is discounted by gamma ** k (1.0 for
        one-step transitions; whole numbers, exact in float32)."""
    @property
    def weights(self) -> npt.NDArray[np.float32]:
        """Importance-sampling weights, each in [0, 1]; all 1.0 for a uniform buffer or beta = 0."""
    @property
    def indices(self) -> npt.NDArray[np.int64]: ...
    @property
    def generations(self) -> npt.NDArray[np.int64]:
        """How many times each sampled slot had been written when it was sampled."""
    def __len__(self) -> int: ...

class _Buffer:
    def add(
        self, obs: _Floats, act: _Floats, reward: float, next_obs: _Floats, terminated: bool | float,
        steps: int | float | None = None,
    ) -> int:
        """Store one transition; returns its slot. steps: the environment steps ``reward`` sums (a k-step
        return), a whole number from 1 to 2**16; None is 1."""
    def extend(
        self, obs: _Floats, act: _Floats, reward: _Floats, next_obs: _Floats, terminated: _Floats,
        steps: _Floats | None = None,
    ) -> npt.NDArray[np.int64]:
        """Store a batch of transitions (leading dimension); returns their slots. steps: one per row, or None
        for 1 each."""
    def sample(self, batch_size: int, beta: float = 0.4) -> Batch:
        """Draw batch_size transitions, with replacement."""
    def update_priorities(self, indices: _Ints, priorities: _Floats, generations: _Ints | None = None) -> None:
        """Set the priorities of sampled slots from signed TD errors (their absolute value is used)."""
    def __len__(self) -> int: ...
    @property
    def capacity(self) -> int: ...
    @property
    def obs_shape(self) -> tuple[int, ...]: ...
    @property
    def act_shape(self) -> tuple[int, ...]: ...
    def _export_state(self) -> dict[str, Any]: ...
    def _restore_state(self, state: dict[str, Any]) -> None: ...

class PrioritizedReplayBuffer(_Buffer):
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
    ) -> None: ...
    @property
    def alpha(self) -> float: ...
    @property
    def eps(self) -> float: ...
    @property
    def min_priority(self) -> float:
        """0: p = (|delta| + eps) ** alpha; above 0: p = max(|delta| + eps, min_priority) ** alpha (LAP)."""
    @property
    def max_priority(self) -> float:
        """The largest |delta| passed to update_priorities so far, at least 1."""
    @property
    def total_priority(self) -> float:
        """The root of the sum tree: the sum of every stored priority."""
    @property
    def min_stored_priority(self) -> float:
        """The smallest positive stored priority (inf when there is none): what normalizes the weights."""
    def priorities(self, indices: _Ints | None = None) -> npt.NDArray[np.float64]:
        """The stored priorities p of indices (default: every filled slot)."""
    def sample_at(self, positions: _Floats, beta: float = 0.4) -> Batch:
        """The transitions at positions in [0, 1) of the sampling distribution, instead of drawn ones."""

class RankPrioritizedReplayBuffer(_Buffer):
    def __init__(
        self,
        capacity: int,
        obs_shape: _Shape,
        act_shape: _Shape,
        *,
        alpha: float = 0.7,
        seed: int | None = None,
    ) -> None: ...
    @property
    def alpha(self) -> float: ...
    @property
    def max_priority(self) -> float:
        """The largest |delta| passed to update_priorities so far, at least 1: what a new transition gets."""
    def priorities(self, indices: _Ints | None = None) -> npt.NDArray[np.float64]:
        """The stored |delta| of indices (default: every filled slot), the keys the ranks sort."""
    def ranks(self, indices: _Ints | None = None) -> npt.NDArray[np.int64]:
        """The ranks of indices (default: every filled slot): 1 for the largest |delta|, ties to the latest set."""

class ReplayBuffer(_Buffer):
    def __init__(self, capacity: int, obs_shape: _Shape, act_shape: _Shape, *, seed: int | None = None) -> None: ...
    def sample_at(self, positions: _Floats, beta: float = 0.4) -> Batch:
        """The transitions at positions in [0, 1) of the sampling distribution, instead of drawn ones."""

def precise_wait(seconds: float, spin: float) -> float:
    """Return ``seconds`` after the call (at once if not above 0): the OS's sleep until ``spin`` seconds before,
    then a busy-wait on the steady clock; without the GIL. ValueError for NaN or more than a week.

    Returns how many seconds after that moment the wait ended (for a moment already past, how long ago it was),
    on the engine's clock: the lateness the OS and the hypervisor caused, apart from the time a thread then takes
    to get the GIL back."""

def lock_memory() -> int:
    """Lock every page of the process in RAM, now and as it maps more (``mlockall(MCL_CURRENT | MCL_FUTURE)``).

    Returns 0, or the errno that refused it (EPERM or ENOMEM without the privilege or the RLIMIT_MEMLOCK for it,
    ENOSYS where the system has no mlockall)."""

def unlock_memory() -> int:
    """Undo :func:`lock_memory` (``munlockall``). Returns 0, or the errno that refused it."""
