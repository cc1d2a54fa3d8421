"""Stored priorities: the transform, the max priority, duplicates, stale updates,
generations, the sum tree's exactness after a million updates, and that every
sampled index is live and of positive priority, including in corner cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pe_ddpg import PrioritizedReplayBuffer
from reference_model import ReferenceBuffer, relative_error, stored_priority, transitions


def filled(capacity: int, n: int, *, alpha: float = 0.6, eps: float = 1e-6, seed: int = 0, obs=1, act=1):
    buf = PrioritizedReplayBuffer(capacity, obs, act, alpha=alpha, eps=eps, seed=seed)
    if n:
        buf.extend(*transitions(n, buf.obs_shape, buf.act_shape))
    return buf


# ---------------------------------------------------------------- the transform and the max priority


@pytest.mark.parametrize("alpha", [0.0, 0.3, 0.6, 1.0, 1.7])
@pytest.mark.parametrize("eps", [0.0, 1e-6, 0.5])
def test_stored_priority_is_abs_delta_plus_eps_to_the_alpha(alpha, eps):
    buf = filled(16, 16, alpha=alpha, eps=eps)
    assert buf.alpha == alpha
    assert buf.eps == eps
    deltas = np.array(
        [0.0, -0.0, 1e-300, -1e-3, 0.25, -1.0, 1.0, 3.0, -7.5, 1e3, -1e6, 2.0**-30, 5e-324, 0.1, -0.1, 42.0]
    )
    buf.update_priorities(np.arange(16), deltas)
    expected = [stored_priority(d, alpha, eps) for d in deltas]
    np.testing.assert_allclose(buf.priorities(), expected, rtol=1e-15, atol=0)
    assert buf.priorities().dtype == np.float64
    if alpha == 0.0:
        assert np.all(buf.priorities() == 1.0)


def test_new_transitions_get_the_max_priority_seen():
    alpha, eps = 0.6, 1e-6
    buf = filled(10, 0, alpha=alpha, eps=eps)
    assert buf.max_priority == 1.0
    assert buf.add([0.0], [0.0], 0.0, [0.0], False) == 0
    assert buf.priorities([0])[0] == stored_priority(1.0, alpha, eps)
    buf.update_priorities([0], [0.5])  # below 1: the max stays 1
    assert buf.max_priority == 1.0
    buf.add([0.0], [0.0], 0.0, [0.0], False)
    assert buf.priorities([1])[0] == stored_priority(1.0, alpha, eps)
    buf.update_priorities([0, 1], [-4.0, 2.5])  # signed: |-4| is the largest
    assert buf.max_priority == 4.0
    slots = buf.extend(*transitions(3, (1,), (1,)))
    np.testing.assert_array_equal(buf.priorities(slots), np.full(3, stored_priority(4.0, alpha, eps)))
    buf.update_priorities(slots, [0.0, 0.0, 0.0])  # the max never decreases
    assert buf.max_priority == 4.0
    assert buf.priorities([buf.add([0.0], [0.0], 0.0, [0.0], False)])[0] == stored_priority(4.0, alpha, eps)


def test_total_priority_is_the_sum_of_the_stored_priorities():
    rng = np.random.default_rng(0)
    buf = filled(1000, 777)
    assert buf.total_priority == pytest.approx(math.fsum(buf.priorities()), rel=1e-13)
    buf.update_priorities(np.arange(777), rng.normal(size=777) * 10)
    assert relative_error(buf.total_priority, math.fsum(buf.priorities())) < 1e-13
    assert PrioritizedReplayBuffer(5, 1, 1).total_priority == 0.0


def test_priorities_of_given_indices():
    buf = filled(20, 12)
    buf.update_priorities(np.arange(12), np.arange(12.0))
    np.testing.assert_array_equal(buf.priorities([3, 3, 0, 11]), buf.priorities()[[3, 3, 0, 11]])
    assert buf.priorities([]).shape == (0,)
    assert buf.priorities().shape == (12,)


# ---------------------------------------------------------------- duplicates and stale updates


def test_duplicate_indices_last_one_wins():
    buf = filled(10, 10, alpha=1.0, eps=0.0)
    buf.update_priorities([3, 5, 3, 3, 5, 7], [1.0, 2.0, 9.0, 4.0, 6.0, 0.5])
    np.testing.assert_array_equal(buf.priorities([3, 5, 7]), [4.0, 6.0, 0.5])
    # the max priority counts every entry, even one that a later duplicate replaced
    assert buf.max_priority == 9.0
    assert relative_error(buf.total_priority, math.fsum(buf.priorities())) < 1e-15


def test_duplicates_from_a_sampled_batch():
    """Sampled batches repeat indices (sorted); the last TD error of each is kept."""
    buf = filled(8, 8, alpha=1.0, eps=0.0, seed=3)
    batch = buf.sample(64)
    assert len(np.unique(batch.indices)) < 64
    deltas = np.arange(64, dtype=np.float64)
    buf.update_priorities(batch.indices, deltas, generations=batch.generations)
    for slot in np.unique(batch.indices):
        assert buf.priorities([slot])[0] == deltas[np.flatnonzero(batch.indices == slot)[-1]]


def test_stale_entries_are_skipped_and_the_rest_applied():
    alpha, eps = 1.0, 0.0
    buf = filled(4, 4, alpha=alpha, eps=eps, seed=1)
    batch = buf.sample(4)
    np.testing.assert_array_equal(batch.indices, [0, 1, 2, 3])
    np.testing.assert_array_equal(batch.generations, [1, 1, 1, 1])
    # slot 0 is overwritten after the batch was sampled: generation 2
    assert buf.add([9.0], [9.0], 9.0, [9.0], True) == 0
    buf.update_priorities(batch.indices, [100.0, 2.0, 3.0, 4.0], generations=batch.generations)
    np.testing.assert_array_equal(buf.priorities(), [1.0, 2.0, 3.0, 4.0])  # slot 0 keeps the new priority
    assert buf.max_priority == 4.0, "a skipped entry must not raise the max priority"
    # without generations the update applies to whatever the slot holds now
    buf.update_priorities(batch.indices[:1], [100.0])
    assert buf.priorities([0])[0] == 100.0
    assert buf.max_priority == 100.0


def test_generations_count_writes():
    buf = filled(3, 0, seed=2)
    for round_ in range(1, 5):
        buf.extend(*transitions(3, (1,), (1,)))
        batch = buf.sample(3)
        np.testing.assert_array_equal(batch.indices, [0, 1, 2])
        np.testing.assert_array_equal(batch.generations, [round_] * 3)
    assert batch.generations.dtype == np.int64
    # 7 more rows than capacity, in one call: every row counts as a write, even those superseded
    buf.extend(*transitions(10, (1,), (1,)))  # slots 0,1,2,0,1,2,0,1,2,0
    np.testing.assert_array_equal(buf.sample(3).generations, [4 + 4, 4 + 3, 4 + 3])


def test_stale_after_extend_larger_than_capacity():
    buf = filled(5, 5, alpha=1.0, eps=0.0, seed=4)
    batch = buf.sample(5)
    buf.extend(*transitions(12, (1,), (1,)))
    before = buf.priorities()
    buf.update_priorities(batch.indices, np.full(5, 77.0), generations=batch.generations)
    np.testing.assert_array_equal(buf.priorities(), before)
    assert buf.max_priority == 1.0


def test_wrong_generations_are_stale_too():
    buf = filled(6, 6, alpha=1.0, eps=0.0)
    buf.update_priorities([0, 1, 2], [5.0, 6.0, 7.0], generations=[0, 2, 1])  # only slot 2 matches (1 write)
    np.testing.assert_array_equal(buf.priorities([0, 1, 2]), [1.0, 1.0, 7.0])


# ---------------------------------------------------------------- drift


def test_no_drift_after_a_million_updates():
    """1e6 random updates over 16 decades, then every slot made tiny: a tree that
    added differences would keep the rounding of the large era; this one must
    match math.fsum of its leaves to 1e-12 relative all along."""
    capacity = 100_003
    rng = np.random.default_rng(12345)
    buf = filled(capacity, capacity, alpha=0.9, eps=1e-8, seed=1)
    for call in range(1000):
        indices = rng.integers(0, capacity, 1000)
        buf.update_priorities(indices, rng.choice([-1.0, 1.0], 1000) * 10.0 ** rng.uniform(-8, 8, 1000))
        if call % 250 == 249:
            assert relative_error(buf.total_priority, math.fsum(buf.priorities())) < 1e-12
    assert relative_error(buf.total_priority, math.fsum(buf.priorities())) < 1e-12
    for start in range(0, capacity, 1000):
        indices = np.arange(start, min(start + 1000, capacity))
        buf.update_priorities(indices, 10.0 ** rng.uniform(-7, -6, len(indices)))
    leaves = buf.priorities()
    assert leaves.max() < 1e-5
    assert relative_error(buf.total_priority, math.fsum(leaves)) < 1e-12
    # the minimum kept up too: beta = 1 weights are exactly p_min / p_i
    batch = buf.sample(1000, beta=1.0)
    np.testing.assert_array_equal(batch.weights, (leaves.min() / leaves[batch.indices]).astype(np.float32))


# ---------------------------------------------------------------- every index live and of positive priority


def assert_valid_draws(buf, calls: int = 200, batch_size: int = 64) -> set[int]:
    p = buf.priorities()
    seen: set[int] = set()
    for _ in range(calls):
        for beta in (0.4,):
            indices = buf.sample(batch_size, beta=beta).indices
            assert indices.dtype == np.int64
            assert np.all((indices >= 0) & (indices < len(buf)))
            assert np.all(p[indices] > 0), f"drew a slot of priority 0: {indices[p[indices] == 0]}"
            assert np.all(np.diff(indices) >= 0)
            seen.update(indices.tolist())
    return seen


def test_capacity_one():
    buf = filled(1, 0, alpha=1.0, eps=0.0)
    buf.add([1.0], [1.0], 1.0, [1.0], True)
    for delta in (1.0, 1e-300, 5e-324, 1e300):
        buf.update_priorities([0], [delta])
        assert assert_valid_draws(buf, calls=5) == {0}
    buf.update_priorities([0], [0.0])
    with pytest.raises(ValueError, match="zero"):
        buf.sample(1)


@pytest.mark.parametrize("positive", [[0], [4], [2], [0, 4], [1, 3], [0, 1, 2, 3, 4]])
def test_capacity_five_with_zero_priorities(positive):
    buf = filled(5, 5, alpha=1.0, eps=0.0)
    deltas = np.zeros(5)
    deltas[positive] = 1.0
    buf.update_priorities(np.arange(5), deltas)
    assert assert_valid_draws(buf, calls=100, batch_size=33) == set(positive)


@pytest.mark.parametrize("capacity", [2, 3, 5, 17, 63, 64, 65, 257, 1000])
def test_most_priorities_zero(capacity):
    """eps = 0: slots of priority 0 (and the padding past the capacity) are never drawn,
    whether the positive slots are first, last, isolated or tiny."""
    rng = np.random.default_rng(capacity)
    buf = filled(capacity, capacity, alpha=0.6, eps=0.0, seed=capacity)
    patterns = [
        [capacity - 1],
        [0],
        [capacity // 2],
        rng.choice(capacity, max(1, capacity // 10), replace=False),
    ]
    for positive in patterns:
        deltas = np.zeros(capacity)
        deltas[positive] = 10.0 ** rng.uniform(-300, 300, len(positive))
        buf.update_priorities(np.arange(capacity), deltas)
        seen = assert_valid_draws(buf, calls=50, batch_size=97)
        assert seen <= set(np.asarray(positive).tolist())


def test_partly_filled_never_draws_past_len():
    for size in (1, 2, 3, 4, 5, 15, 16, 17, 100):
        buf = filled(1000, size, alpha=0.6, eps=1e-6, seed=size)
        # the last filled slot holds almost all the mass: draws crowd against len - 1
        buf.update_priorities([size - 1], [1e200])
        assert max(assert_valid_draws(buf, calls=20, batch_size=128)) == size - 1


def test_tiny_positive_priorities_among_zeros():
    """Subnormal priorities: the total is barely positive, the strides underflow to zero."""
    buf = filled(7, 7, alpha=1.0, eps=0.0)
    buf.update_priorities(np.arange(7), [0, 0, 0, 5e-324, 0, 0, 0])
    assert assert_valid_draws(buf, calls=20, batch_size=256) == {3}
    buf.update_priorities(np.arange(7), [0, 5e-324, 0, 0, 0, 0, 5e-324])
    assert assert_valid_draws(buf, calls=50, batch_size=256) <= {1, 6}


def test_huge_and_tiny_priorities_together():
    """One slot holds nearly the whole mass; its neighbours are below its rounding."""
    buf = filled(9, 9, alpha=1.0, eps=0.0)
    buf.update_priorities(np.arange(9), [0, 1e-300, 0, 1e300, 1.0, 0, 0, 1e-20, 0])
    seen = assert_valid_draws(buf, calls=50, batch_size=256)
    assert 3 in seen
    assert seen <= {1, 3, 4, 7}


@pytest.mark.parametrize("seed", range(5))
def test_random_zero_patterns(seed):
    rng = np.random.default_rng(seed)
    capacity = int(rng.integers(1, 300))
    buf = filled(
        capacity, int(rng.integers(1, capacity + 1)), alpha=float(rng.uniform(0.1, 2)), eps=0.0, seed=seed
    )
    model = ReferenceBuffer(capacity, (1,), (1,), alpha=buf.alpha, eps=0.0)
    model.extend(*transitions(len(buf), (1,), (1,)))
    for _ in range(20):
        size = len(buf)
        deltas = np.where(rng.random(size) < 0.8, 0.0, 10.0 ** rng.uniform(-20, 20, size))
        deltas[rng.integers(size)] = 1.0  # at least one positive
        buf.update_priorities(np.arange(size), deltas)
        model.update(range(size), deltas)
        assert_valid_draws(buf, calls=5, batch_size=int(rng.integers(1, 500)))
        model.check_stratified(buf.sample(50).indices)
