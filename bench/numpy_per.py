"""A prioritized replay buffer in plain numpy: the benchmark's "no C++" peer.

This is what a careful user writes without a compiler: a binary sum tree (and a
min tree, for the importance weights) in flat float64 arrays, 1-based, leaves
at ``[P, 2P)`` with ``P`` the smallest power of two >= capacity, and every batch
operation walked one vectorized level at a time, so that a batch of B costs
about ``log2(P)`` numpy calls per step instead of ``B * log2(P)`` Python steps.

Semantics match pe_ddpg's buffer, so the benchmark compares like with like:

- stored priority ``(|delta| + eps) ** alpha``; a new transition gets the largest
  raw ``|delta|`` seen so far (at least 1);
- a parent is always recomputed from its two children (no delta propagation,
  so the root never drifts); duplicate indices in one update: the last one wins
  (numpy's fancy assignment);
- stratified sampling: ``[0, total)`` cut into B equal ranges, one uniform draw
  in each; every returned index is in ``[0, len)``;
- importance weights ``(p_i / p_min) ** -beta`` with ``p_min`` the smallest live
  priority (the min tree's root), so every weight is <= 1;
- storage: one preallocated float32 array per field, written as a ring.

What it leaves out (none of it changes the timings by much): input validation,
generation counters for stale updates, save/load, thread safety.
"""

from __future__ import annotations

import numpy as np


class NumpyPrioritizedReplayBuffer:
    """Proportional prioritized replay with a vectorized numpy sum tree."""

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        *,
        alpha: float = 0.6,
        eps: float = 1e-6,
        seed: int | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = int(capacity)
        self.alpha = float(alpha)
        self.eps = float(eps)
        self._leaves = 1 << max(0, (self.capacity - 1).bit_length())  # P: a power of two >= capacity
        self._depth = self._leaves.bit_length() - 1  # levels below the root
        self._sum = np.zeros(2 * self._leaves, dtype=np.float64)
        self._min = np.full(2 * self._leaves, np.inf, dtype=np.float64)
        self.obs = np.zeros((self.capacity, obs_dim), dtype=np.float32)
        self.act = np.zeros((self.capacity, act_dim), dtype=np.float32)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, obs_dim), dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)
        self._rng = np.random.default_rng(seed)
        self._size = 0
        self._cursor = 0
        self.max_priority = 1.0
        self._new_priority = self._transform(1.0)
        self._offsets = np.arange(1024, dtype=np.float64)  # 0, 1, 2, ... for the strata; grown on demand

    def __len__(self) -> int:
        return self._size

    @property
    def tree_bytes(self) -> int:
        """Bytes of the sum and min trees."""
        return self._sum.nbytes + self._min.nbytes

    def _transform(self, magnitude):  # type: ignore[no-untyped-def]
        return (magnitude + self.eps) ** self.alpha

    # ------------------------------------------------------------------ tree

    def _set(self, slots: np.ndarray, values: np.ndarray) -> None:
        """Sets leaves slots[k] = values[k] and recomputes their ancestors, one level per step."""
        s, m = self._sum, self._min
        nodes = slots + self._leaves
        s.put(nodes, values)  # take/put: faster than fancy indexing on 1-D arrays
        m.put(nodes, np.where(values > 0.0, values, np.inf))
        # Children pairs (2k, 2k + 1) are row k of these views.
        sum_pairs = s.reshape(self._leaves, 2)
        min_pairs = m.reshape(self._leaves, 2)
        for _ in range(self._depth):
            nodes = nodes >> 1
            # Each level is recomputed after all of its children are final, so
            # a node reached twice is merely written twice with the same value.
            children = np.take(sum_pairs, nodes, axis=0)
            s.put(nodes, children[:, 0] + children[:, 1])
            children = np.take(min_pairs, nodes, axis=0)
            m.put(nodes, np.minimum(children[:, 0], children[:, 1]))

    def _set_range(self, first: int, count: int, value: float) -> None:
        """Sets the leaves [first, first + count) to value: contiguous, so every level is one slice."""
        s, m = self._sum, self._min
        lo, hi = first + self._leaves, first + count + self._leaves - 1  # inclusive node range
        s[lo : hi + 1] = value
        m[lo : hi + 1] = value if value > 0.0 else np.inf
        for _ in range(self._depth):
            lo, hi = lo >> 1, hi >> 1
            s[lo : hi + 1] = s[2 * lo : 2 * hi + 2 : 2] + s[2 * lo + 1 : 2 * hi + 2 : 2]
            np.minimum(m[2 * lo : 2 * hi + 2 : 2], m[2 * lo + 1 : 2 * hi + 2 : 2], out=m[lo : hi + 1])

    def _set_one(self, slot: int, value: float) -> None:
        """The single-leaf path: scalar Python, cheaper than 2 * depth numpy calls on 1-element arrays."""
        s, m = self._sum, self._min
        node = slot + self._leaves
        s[node] = value
        m[node] = value if value > 0.0 else np.inf
        for _ in range(self._depth):
            node >>= 1
            left = 2 * node
            s[node] = s[left] + s[left + 1]
            a, b = m[left], m[left + 1]
            m[node] = a if a < b else b

    def _find(self, targets: np.ndarray) -> np.ndarray:
        """The leaf whose prefix range holds each target; the batch walks down together."""
        s = self._sum
        node = np.ones(targets.shape[0], dtype=np.int64)
        residual = targets  # the caller's scratch
        for _ in range(self._depth):
            node <<= 1  # the left child
            left = s.take(node)
            right = residual >= left
            np.subtract(residual, left, out=residual, where=right)
            node += right
        slots = node - self._leaves
        # Rounding can walk a target at (or a hair below) the total into the
        # zero padding past the last live leaf: that target belongs to it.
        np.minimum(slots, self._size - 1, out=slots)
        return slots

    # ------------------------------------------------------------------ API

    def add(self, obs, act, reward, next_obs, terminated) -> int:  # type: ignore[no-untyped-def]
        i = self._cursor
        self.obs[i] = obs
        self.act[i] = act
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.terminated[i] = terminated
        self._cursor = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)
        self._set_one(i, self._new_priority)
        return i

    def extend(self, obs, act, reward, next_obs, terminated) -> np.ndarray:  # type: ignore[no-untyped-def]
        n = len(obs)
        slots = (self._cursor + np.arange(n, dtype=np.int64)) % self.capacity
        keep = slice(max(0, n - self.capacity), n)  # more rows than slots: the last capacity survive
        kept = slots[keep]
        first = kept[0]
        count = len(kept)
        # The ring in at most two contiguous pieces: slice copies, not fancy writes.
        head = min(count, self.capacity - first)
        for field, rows in (
            (self.obs, obs),
            (self.act, act),
            (self.reward, reward),
            (self.next_obs, next_obs),
            (self.terminated, terminated),
        ):
            rows = rows[keep]
            field[first : first + head] = rows[:head]
            if head < count:
                field[: count - head] = rows[head:]
        self._cursor = int((self._cursor + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)
        self._set_range(int(first), head, self._new_priority)
        if head < count:
            self._set_range(0, count - head, self._new_priority)
        return slots

    def sample(self, batch_size: int, beta: float = 0.4) -> dict[str, np.ndarray]:
        if self._size == 0:
            raise ValueError("cannot sample from an empty buffer")
        if batch_size > self._offsets.shape[0]:
            self._offsets = np.arange(batch_size, dtype=np.float64)
        total = self._sum[1]
        targets = self._rng.random(batch_size)
        targets += self._offsets[:batch_size]
        targets *= total / batch_size
        np.minimum(targets, np.nextafter(total, 0.0), out=targets)
        slots = self._find(targets)
        priorities = self._sum.take(slots + self._leaves)
        weights = (priorities / self._min[1]) ** -beta
        return {
            "obs": self.obs.take(slots, axis=0),
            "act": self.act.take(slots, axis=0),
            "reward": self.reward.take(slots),
            "next_obs": self.next_obs.take(slots, axis=0),
            "terminated": self.terminated.take(slots),
            "weights": weights.astype(np.float32),
            "indices": slots,
        }

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        magnitude = np.abs(np.asarray(td_errors, dtype=np.float64))
        self.max_priority = max(self.max_priority, float(magnitude.max()))
        self._new_priority = self._transform(self.max_priority)
        self._set(np.asarray(indices, dtype=np.int64), self._transform(magnitude))

    def priorities(self) -> np.ndarray:
        """The stored priorities of the filled slots."""
        return self._sum[self._leaves : self._leaves + self._size].copy()

    @property
    def total_priority(self) -> float:
        return float(self._sum[1])
