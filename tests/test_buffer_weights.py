"""Importance-sampling weights against their closed form.

w_i = (N P(i)) ** -beta / max_j (N P(j)) ** -beta, the max over every live
slot of positive priority (not just the batch): every weight is <= 1, the
slot of the smallest positive priority has weight 1, and beta = 0 gives
exactly 1. Weights are float32.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pe_ddpg import PrioritizedReplayBuffer, ReplayBuffer
from reference_model import FLOAT32_TINY, ReferenceBuffer, transitions

BETAS = [0.0, 0.1, 0.4, 0.5, 0.77, 0.99, 1.0]


def build(
    seed: int,
    capacity: int = 500,
    filled: int = 430,
    low: float = -4,
    high: float = 4,
    alpha: float = 0.6,
    eps: float = 1e-6,
    zeros: int = 0,
):
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplayBuffer(capacity, 2, 1, alpha=alpha, eps=eps, seed=seed)
    model = ReferenceBuffer(capacity, (2,), (1,), alpha=alpha, eps=eps)
    fields = transitions(filled, (2,), (1,))
    buf.extend(*fields)
    model.extend(*fields)
    size = len(buf)
    deltas = rng.choice([-1.0, 1.0], size) * 10.0 ** rng.uniform(low, high, size)
    if zeros:
        deltas[rng.choice(size, zeros, replace=False)] = 0.0
    buf.update_priorities(np.arange(size), deltas)
    model.update(range(size), deltas)
    return buf, model


def assert_weights_match(batch, model: ReferenceBuffer, beta: float) -> None:
    assert batch.weights.dtype == np.float32
    expected = model.weights(batch.indices, beta)
    np.testing.assert_allclose(batch.weights, expected, rtol=1e-6, atol=FLOAT32_TINY)
    assert np.all(batch.weights <= 1.0)


@pytest.mark.parametrize("beta", BETAS)
def test_weights_match_the_closed_form(beta):
    buf, model = build(seed=1)
    for _ in range(20):
        assert_weights_match(buf.sample(256, beta=beta), model, beta)


def test_beta_zero_gives_exactly_one():
    buf, _ = build(seed=2, low=-12, high=12, alpha=1.0, eps=0.0, zeros=50)
    for _ in range(10):
        weights = buf.sample(512, beta=0.0).weights
        assert weights.dtype == np.float32
        assert np.all(weights == np.float32(1.0))


def test_beta_one_is_the_ratio_to_the_smallest_priority():
    """beta = 1: w_i = p_min / p_i, computed in float64 and rounded once to float32."""
    buf, model = build(seed=3, low=-6, high=6)
    p = buf.priorities()
    p_min = p[p > 0].min()
    batch = buf.sample(1000, beta=1.0)
    np.testing.assert_array_equal(batch.weights, (p_min / p[batch.indices]).astype(np.float32))
    assert_weights_match(batch, model, 1.0)


@pytest.mark.parametrize("beta", [0.3, 1.0])
def test_normalized_by_the_whole_buffer_not_the_batch(beta):
    """A slot of tiny priority that the batch (almost surely) misses still sets the scale."""
    buf, model = build(seed=4, low=0, high=1, alpha=1.0, eps=0.0)
    buf.update_priorities([17], [1e-9])
    model.update([17], [1e-9])
    for _ in range(10):
        batch = buf.sample(64, beta=beta)
        assert 17 not in batch.indices
        assert batch.weights.max() < 1e-2
        assert_weights_match(batch, model, beta)


@pytest.mark.parametrize("beta", [0.3, 0.5, 1.0])
def test_the_smallest_priority_has_weight_one(beta):
    buf = PrioritizedReplayBuffer(4, 1, 1, alpha=0.6, seed=5)
    model = ReferenceBuffer(4, (1,), (1,), alpha=0.6)
    fields = transitions(4, (1,), (1,))
    buf.extend(*fields)
    model.extend(*fields)
    buf.update_priorities([0, 1, 2, 3], [3.0, 1.0, 2.0, 4.0])
    model.update([0, 1, 2, 3], [3.0, 1.0, 2.0, 4.0])
    batch = buf.sample(100, beta=beta)
    assert 1 in batch.indices
    assert np.all(batch.weights[batch.indices == 1] == 1.0)
    assert np.all(batch.weights[batch.indices != 1] < 1.0)
    assert_weights_match(batch, model, beta)


def test_minimum_follows_updates_and_overwrites():
    """The minimum is recomputed when the smallest slot is raised or overwritten."""
    buf = PrioritizedReplayBuffer(10, 1, 1, alpha=1.0, eps=0.0, seed=6)
    model = ReferenceBuffer(10, (1,), (1,), alpha=1.0, eps=0.0)
    fields = transitions(10, (1,), (1,))
    buf.extend(*fields)
    model.extend(*fields)
    deltas = np.arange(1.0, 11.0)  # slot i holds i + 1
    buf.update_priorities(np.arange(10), deltas)
    model.update(range(10), deltas)
    assert_weights_match(buf.sample(50, beta=1.0), model, 1.0)
    for step in range(9):
        # raise the current minimum above everything: the next one becomes the minimum
        smallest = step
        buf.update_priorities([smallest], [100.0 + step])
        model.update([smallest], [100.0 + step])
        assert model.min_positive() == step + 2.0
        batch = buf.sample(50, beta=1.0)
        assert_weights_match(batch, model, 1.0)
    # an overwrite replaces slot 0 (the oldest) by a new transition at max priority 108
    assert buf.add([0.0], [0.0], 0.0, [0.0], False) == 0
    model.add([0.0], [0.0], 0.0, [0.0], False)
    assert_weights_match(buf.sample(50, beta=1.0), model, 1.0)


def test_zero_priorities_do_not_count_as_the_minimum():
    """With eps = 0 a slot may hold priority 0: it is never drawn and does not set the scale."""
    buf, model = build(seed=7, low=-2, high=2, alpha=0.6, eps=0.0, zeros=200)
    assert (buf.priorities() == 0).sum() == 200
    for beta in (0.4, 1.0):
        batch = buf.sample(500, beta=beta)
        assert np.all(buf.priorities(batch.indices) > 0)
        assert_weights_match(batch, model, beta)
        assert batch.weights.min() > 0


def test_partly_filled_buffer_uses_only_live_slots():
    buf, model = build(seed=8, capacity=1000, filled=10)
    for beta in BETAS:
        assert_weights_match(buf.sample(40, beta=beta), model, beta)


def test_weights_across_sixteen_decades_do_not_overflow():
    """Ratios far below float32's normal range: weights underflow gracefully, never NaN."""
    buf, model = build(seed=9, low=-150, high=150, alpha=1.0, eps=0.0)
    for beta in (0.25, 0.5, 1.0):
        batch = buf.sample(300, beta=beta)
        assert np.all(np.isfinite(batch.weights))
        assert np.all((batch.weights >= 0) & (batch.weights <= 1))
        assert_weights_match(batch, model, beta)


def test_single_slot_has_weight_one():
    buf = PrioritizedReplayBuffer(1, 1, 1, seed=0)
    buf.add([1.0], [2.0], 3.0, [4.0], False)
    buf.update_priorities([0], [123.0])
    for beta in BETAS:
        assert np.all(buf.sample(5, beta=beta).weights == 1.0)


@pytest.mark.parametrize("beta", [0.0, 0.4, 1.0])
def test_uniform_buffer_weights_are_one(beta):
    buf = ReplayBuffer(20, 1, 1, seed=0)
    buf.extend(*transitions(15, (1,), (1,)))
    buf.update_priorities(np.arange(15), np.linspace(-5, 5, 15))
    weights = buf.sample(100, beta=beta).weights
    assert weights.dtype == np.float32
    assert np.all(weights == 1.0)


@pytest.mark.parametrize("beta", [0.3, 0.6, 0.77, 0.9])
def test_weights_stay_accurate_for_small_normal_ratios(beta):
    """Ratios p_min / p_i from 1 down to 1e-37 (still normal in float32) keep
    weights accurate to 1e-6 relative. A float32 pow once lost up to 2e-6 here
    (about 30 ulps) for these betas: beta rounded to float32 carries an error
    that the power multiplies by |ln ratio|, up to 85."""
    buf = PrioritizedReplayBuffer(40, 1, 1, alpha=1.0, eps=0.0, seed=10)
    model = ReferenceBuffer(40, (1,), (1,), alpha=1.0, eps=0.0)
    fields = transitions(40, (1,), (1,))
    buf.extend(*fields)
    model.extend(*fields)
    deltas = 10.0 ** np.linspace(-37, 0, 40)  # slot 0 (1e-37) is the minimum
    buf.update_priorities(np.arange(40), deltas)
    model.update(range(40), deltas)
    p = model.live_priorities()
    smallest_ratio = 1.0
    for _ in range(20):
        batch = buf.sample(64, beta=beta)
        assert_weights_match(batch, model, beta)
        smallest_ratio = min(smallest_ratio, float(np.min(p.min() / p[batch.indices])))
    assert smallest_ratio <= 1e-37  # the slot of priority 1 was drawn


@pytest.mark.parametrize("smallest", [1e-148, 1e-320])  # normal, and subnormal (its ratios lose precision)
@pytest.mark.parametrize("beta", [0.0625, 0.1, 0.5])
def test_weights_when_the_ratio_underflows_double(smallest, beta):
    """Priorities 1e-148 and 1e300: p_min / p_i = 1e-448 underflows float64, yet
    with beta = 0.0625 the weight 1e-28 is a normal float32. It once came out 0."""
    buf = PrioritizedReplayBuffer(2, 1, 1, alpha=1.0, eps=0.0, seed=11)
    model = ReferenceBuffer(2, (1,), (1,), alpha=1.0, eps=0.0)
    fields = transitions(2, (1,), (1,))
    buf.extend(*fields)
    model.extend(*fields)
    buf.update_priorities([0, 1], [smallest, 1e300])
    model.update([0, 1], [smallest, 1e300])
    batch = buf.sample(16, beta=beta)
    assert set(batch.indices) == {1}
    assert_weights_match(batch, model, beta)
    expected = 10.0 ** (beta * (math.log10(smallest) - 300.0))
    assert batch.weights[0] == pytest.approx(expected, rel=1e-6, abs=FLOAT32_TINY)
    if expected > 1e-38:
        assert batch.weights[0] > 0
