"""Which slots a batch draws: the sampling distribution and its stratification.

Prioritized sampling must draw slot i with probability P(i) = p_i / sum p,
p_i = (|delta_i| + eps) ** alpha, in batches that are stratified: [0, total)
cut into B equal ranges, one draw in each. The uniform buffer draws i.i.d.
uniform indices from the filled part.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pe_ddpg import PrioritizedReplayBuffer, ReplayBuffer
from reference_model import ReferenceBuffer, check_stratified, grouped_chisquare, transitions
from scipy import stats

P_VALUE_FLOOR = 1e-4


def sampled_counts(buf, calls: int, batch_size: int, minlength: int) -> np.ndarray:
    counts = np.zeros(minlength, dtype=np.int64)
    for _ in range(calls):
        indices = buf.sample(batch_size, beta=0.4).indices
        counts += np.bincount(indices, minlength=minlength)
    return counts


def fill(buf, model: ReferenceBuffer, n: int, start: int = 0) -> None:
    fields = transitions(n, buf.obs_shape, buf.act_shape, start)
    slots = buf.extend(*fields)
    assert list(slots) == model.extend(*fields)


def log_uniform_deltas(rng: np.random.Generator, n: int, low: float, high: float) -> np.ndarray:
    """Signed TD errors whose magnitudes are spread evenly over the decades [10**low, 10**high]."""
    return rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(low, high, n)


def scenario_partly_filled(seed: int):
    """Capacity 1000 (no power of two or four), 613 slots filled, |delta| over 12 decades."""
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplayBuffer(1000, 3, 2, alpha=0.6, eps=1e-6, seed=seed)
    model = ReferenceBuffer(1000, (3,), (2,), alpha=0.6, eps=1e-6)
    fill(buf, model, 613)
    deltas = log_uniform_deltas(rng, 613, -6, 6)
    buf.update_priorities(np.arange(613), deltas)
    model.update(range(613), deltas)
    return buf, model


def scenario_wrapped(seed: int):
    """Capacity 777, 2000 transitions written (the ring wrapped twice), then some
    slots re-prioritized, then 100 new transitions that take the max priority."""
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplayBuffer(777, 2, 1, alpha=0.7, eps=1e-3, seed=seed)
    model = ReferenceBuffer(777, (2,), (1,), alpha=0.7, eps=1e-3)
    fill(buf, model, 2000)
    slots = rng.choice(777, 500, replace=False)
    deltas = log_uniform_deltas(rng, 500, -4, 1.5)
    buf.update_priorities(slots, deltas)
    model.update(slots, deltas)
    fill(buf, model, 100, start=2000)
    return buf, model


def scenario_sixteen_decades(seed: int):
    """alpha = 1 and eps = 0: stored priorities from 1e-8 to 1e8, and some exactly zero."""
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplayBuffer(1500, 1, 1, alpha=1.0, eps=0.0, seed=seed)
    model = ReferenceBuffer(1500, (1,), (1,), alpha=1.0, eps=0.0)
    fill(buf, model, 1400)
    deltas = log_uniform_deltas(rng, 1400, -8, 8)
    deltas[rng.choice(1400, 100, replace=False)] = 0.0
    buf.update_priorities(np.arange(1400), deltas)
    model.update(range(1400), deltas)
    return buf, model


def scenario_log_spaced(seed: int):
    """Every slot one step further down a log scale: 1 ... 1e-4, so the small slots
    together carry a real share of the mass; capacity 301, filled to 300."""
    buf = PrioritizedReplayBuffer(301, 1, 1, alpha=0.5, eps=0.0, seed=seed)
    model = ReferenceBuffer(301, (1,), (1,), alpha=0.5, eps=0.0)
    fill(buf, model, 300)
    deltas = 10.0 ** np.linspace(0, -8, 300)  # stored: 10 ** linspace(0, -4)
    buf.update_priorities(np.arange(300), deltas)
    model.update(range(300), deltas)
    return buf, model


def scenario_alpha_zero(seed: int):
    """alpha = 0: whatever the TD errors, every slot is equally likely."""
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplayBuffer(500, 1, 1, alpha=0.0, seed=seed)
    model = ReferenceBuffer(500, (1,), (1,), alpha=0.0)
    fill(buf, model, 450)
    deltas = log_uniform_deltas(rng, 450, -6, 6)
    buf.update_priorities(np.arange(450), deltas)
    model.update(range(450), deltas)
    return buf, model


SCENARIOS = {
    "partly_filled": scenario_partly_filled,
    "wrapped": scenario_wrapped,
    "sixteen_decades": scenario_sixteen_decades,
    "log_spaced": scenario_log_spaced,
    "alpha_zero": scenario_alpha_zero,
}


# One draw per call is an i.i.d. sample from P, for which the chi-square test is
# calibrated. Full batches are stratified, which makes the counts far less
# variable than multinomial ones: the test is then conservative (p-values near
# 1), yet any bias in P shows up at once, as the power test below checks.
DRAWS = {"single_draws": (100_000, 1), "stratified_batches": (300, 1000), "odd_batches": (3000, 37)}


@pytest.mark.parametrize("draws", DRAWS)
@pytest.mark.parametrize("name", SCENARIOS)
def test_sampled_frequencies_match_p_alpha(name, draws):
    buf, model = SCENARIOS[name](seed=20240611)
    np.testing.assert_allclose(buf.priorities(), model.live_priorities(), rtol=1e-14, atol=0)
    calls, batch_size = DRAWS[draws]
    counts = sampled_counts(buf, calls=calls, batch_size=batch_size, minlength=buf.capacity)
    assert not counts[len(buf) :].any(), "a slot beyond the filled part was drawn"
    p_value = grouped_chisquare(counts[: len(buf)], model.probabilities())
    assert p_value > P_VALUE_FLOOR, f"{name}, {draws}: chi-square p-value {p_value:.3g}"


@pytest.mark.parametrize("draws", DRAWS)
@pytest.mark.slow
def test_chisquare_detects_a_wrong_distribution(draws):
    """The test above has power: the same draws reject slightly wrong distributions."""
    buf, model = scenario_partly_filled(seed=7)
    calls, batch_size = DRAWS[draws]
    counts = sampled_counts(buf, calls=calls, batch_size=batch_size, minlength=len(buf))
    p = model.live_priorities()
    assert grouped_chisquare(counts, p / p.sum()) > P_VALUE_FLOOR
    for wrong in (p**1.1, p**0.9, np.ones_like(p)):  # alpha off by 10%, or no prioritization
        assert grouped_chisquare(counts, wrong / wrong.sum()) < 1e-10


def test_new_transitions_take_the_max_priority_in_the_distribution():
    """After |delta| = 50 was seen, a new transition is 50 ** alpha times likelier than one with delta 0."""
    buf = PrioritizedReplayBuffer(64, 1, 1, alpha=0.5, eps=0.0, seed=3)
    model = ReferenceBuffer(64, (1,), (1,), alpha=0.5, eps=0.0)
    fill(buf, model, 40)
    deltas = np.where(np.arange(40) == 0, 50.0, 1.0)
    buf.update_priorities(np.arange(40), deltas)
    model.update(range(40), deltas)
    fill(buf, model, 10, start=40)
    counts = sampled_counts(buf, calls=200, batch_size=500, minlength=len(buf))
    assert grouped_chisquare(counts, model.probabilities()) > P_VALUE_FLOOR
    # slots 40..49 are new: each has the priority of slot 0
    np.testing.assert_array_equal(buf.priorities(np.arange(40, 50)), np.full(10, buf.priorities([0])[0]))


@pytest.mark.parametrize("filled", [700, 2500])
def test_uniform_buffer_draws_uniformly_from_the_filled_part(filled):
    buf = ReplayBuffer(1000, 2, 1, seed=11)
    buf.extend(*transitions(filled, (2,), (1,)))
    size = len(buf)
    counts = np.zeros(buf.capacity, dtype=np.int64)
    for _ in range(200):
        batch = buf.sample(1000, beta=0.7)
        np.testing.assert_array_equal(batch.weights, np.ones(1000, np.float32))
        counts += np.bincount(batch.indices, minlength=buf.capacity)
    assert not counts[size:].any()
    # i.i.d. draws: the plain chi-square test applies exactly
    p_value = stats.chisquare(counts[:size]).pvalue
    assert p_value > P_VALUE_FLOOR


def test_uniform_buffer_samples_with_replacement_and_unsorted():
    buf = ReplayBuffer(10, 1, 1, seed=5)
    buf.extend(*transitions(10, (1,), (1,)))
    batch = buf.sample(200)
    assert len(np.unique(batch.indices)) == 10  # every slot shows up, so many repeat
    assert np.any(np.diff(batch.indices) < 0), "uniform draws are i.i.d., not stratified"


# ---------------------------------------------------------------- stratification


@pytest.mark.parametrize("size", [1, 2, 3, 4, 5, 16, 17, 64, 100, 1000, 1023, 1025])
@pytest.mark.parametrize("alpha", [0.0, 0.6, 1.0])
def test_equal_priorities_and_batch_equal_to_len_draw_every_index_once(size, alpha):
    buf = PrioritizedReplayBuffer(size + 3, 1, 1, alpha=alpha, seed=size)
    buf.extend(*transitions(size, (1,), (1,)))
    for _ in range(20):
        np.testing.assert_array_equal(buf.sample(size).indices, np.arange(size))
    # a multiple of the length draws every index that many times, in order
    np.testing.assert_array_equal(buf.sample(3 * size).indices, np.repeat(np.arange(size), 3))


def test_every_index_once_after_the_ring_wraps_and_after_equal_updates():
    buf = PrioritizedReplayBuffer(100, 1, 1, alpha=0.6, seed=1)
    buf.extend(*transitions(250, (1,), (1,)))
    assert len(buf) == 100
    for _ in range(10):
        np.testing.assert_array_equal(buf.sample(100).indices, np.arange(100))
    buf.update_priorities(np.arange(100), np.full(100, -2.5))  # equal again, but no longer the new priority
    for _ in range(10):
        np.testing.assert_array_equal(buf.sample(100).indices, np.arange(100))


def test_half_batch_draws_one_index_from_each_pair():
    buf = PrioritizedReplayBuffer(64, 1, 1, seed=9)
    buf.extend(*transitions(64, (1,), (1,)))
    for _ in range(20):
        indices = buf.sample(32).indices
        np.testing.assert_array_equal(indices // 2, np.arange(32))


@pytest.mark.parametrize("batch_size", [1, 7, 256, 999])
@pytest.mark.parametrize("seed", [0, 1])
def test_each_draw_lies_in_its_stratum(batch_size, seed):
    rng = np.random.default_rng(seed)
    buf = PrioritizedReplayBuffer(300, 1, 1, alpha=0.8, eps=0.0, seed=seed)
    model = ReferenceBuffer(300, (1,), (1,), alpha=0.8, eps=0.0)
    fill(buf, model, 290)
    deltas = log_uniform_deltas(rng, 290, -3, 3)
    deltas[rng.choice(290, 60, replace=False)] = 0.0  # zero slots scattered between positive ones
    buf.update_priorities(np.arange(290), deltas)
    model.update(range(290), deltas)
    p = model.live_priorities()
    total = math.fsum(p)
    for _ in range(20):
        indices = buf.sample(batch_size).indices
        assert np.all(np.diff(indices) >= 0), "stratified indices come out sorted"
        assert np.all(p[indices] > 0)
        model.check_stratified(indices)
        # a slot covering L strata is drawn between floor(L) - 1 and ceil(L) + 1 times
        strata = batch_size * p / total
        drawn = np.bincount(indices, minlength=len(p))
        assert np.all(drawn >= np.floor(strata) - 1)
        assert np.all(drawn <= np.ceil(strata) + 1)


def test_check_stratified_rejects_unstratified_indices():
    """The stratum check itself can fail: i.i.d. indices violate it."""
    p = np.ones(100)
    rng = np.random.default_rng(0)
    with pytest.raises(AssertionError):
        check_stratified(p, np.sort(rng.integers(0, 100, 100)))
