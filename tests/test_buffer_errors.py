"""Bad input: the documented exception, and the buffer exactly as it was.

Every rejected call is checked with assert_rejected: the full exported state
(transitions, cursor, size, priorities, max priority, generations, RNG state),
len, priorities(), total_priority and max_priority are unchanged, and the next
sample equals that of a twin pickled before the call.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pe_ddpg import PrioritizedReplayBuffer, ReplayBuffer
from reference_model import assert_rejected, priority_limit, stored_priority, transitions

KINDS = [PrioritizedReplayBuffer, ReplayBuffer]
GOOD = ([0.5, 0.5], [0.25], 1.0, [0.5, 0.5], False)  # a valid add() for obs_shape 2, act_shape 1
FIELDS = ("obs", "act", "reward", "next_obs", "terminated")


@pytest.fixture(params=KINDS, ids=lambda k: k.__name__)
def buf(request):
    """A wrapped buffer with varied priorities (prioritized) and some history."""
    kind = request.param
    b = kind(13, 2, 1, seed=99)
    b.extend(*transitions(20, (2,), (1,)))
    if kind is PrioritizedReplayBuffer:
        b.update_priorities(np.arange(13), np.linspace(-3, 5, 13))
    return b


@pytest.fixture
def pbuf():
    b = PrioritizedReplayBuffer(13, 2, 1, alpha=1.0, eps=0.0, seed=7)
    b.extend(*transitions(20, (2,), (1,)))
    b.update_priorities(np.arange(13), np.linspace(-3, 5, 13))
    return b


def replace(args: tuple, field: str, value) -> tuple:
    out = list(args)
    out[FIELDS.index(field)] = value
    return tuple(out)


def batch_args(n: int = 4) -> tuple:
    return transitions(n, (2,), (1,), start=100)


# ---------------------------------------------------------------- add


@pytest.mark.parametrize(
    ("field", "value", "shape"),
    [
        ("obs", [1.0, 2.0, 3.0], "(3,)"),
        ("obs", [[1.0, 2.0]], "(1, 2)"),
        ("act", [1.0, 2.0], "(2,)"),
        ("act", 1.0, "()"),
        ("reward", [1.0, 2.0], "(2,)"),
        ("next_obs", [1.0], "(1,)"),
        ("terminated", [0, 1], "(2,)"),
    ],
)
def test_add_wrong_shape(buf, field, value, shape):
    expected = {"obs": "(2,)", "act": "(1,)", "reward": "()", "next_obs": "(2,)", "terminated": "()"}[field]
    info = assert_rejected(buf, ValueError, lambda: buf.add(*replace(GOOD, field, value)))
    message = str(info.value)
    for part in (field, expected, shape):
        assert part in message, message


@pytest.mark.parametrize("field", FIELDS[:4])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e39])
def test_add_non_finite(buf, field, bad):
    value = bad if field == "reward" else [bad] * (1 if field == "act" else 2)
    info = assert_rejected(buf, ValueError, lambda: buf.add(*replace(GOOD, field, value)))
    assert field in str(info.value)


@pytest.mark.parametrize("bad", [2, -1, 0.5, math.nan, math.inf, np.array(3.0)])
def test_add_terminated_not_zero_or_one(buf, bad):
    info = assert_rejected(buf, ValueError, lambda: buf.add(*replace(GOOD, "terminated", bad)))
    assert "terminated" in str(info.value)


@pytest.mark.parametrize("field", FIELDS)
# Each id names the value's type, not its repr, which for object() holds an address: pytest-xdist's workers must
# collect the same ids.
@pytest.mark.parametrize("bad", ["1.0", b"x", None, object(), 1 + 2j, {"a": 1}],
                         ids=["str", "bytes", "None", "object", "complex", "dict"])
def test_add_wrong_type(buf, field, bad):
    if field in ("obs", "next_obs"):
        bad = [bad, bad]
    elif field == "act":
        bad = [bad]
    info = assert_rejected(buf, TypeError, lambda: buf.add(*replace(GOOD, field, bad)))
    assert field in str(info.value)


def test_add_huge_python_int(buf):
    assert_rejected(buf, ValueError, lambda: buf.add(*replace(GOOD, "reward", 10**400)))


# ---------------------------------------------------------------- extend


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("act", np.zeros((3, 1))),
        ("act", np.zeros((4, 2))),
        ("reward", np.zeros(5)),
        ("next_obs", np.zeros((4, 3))),
        ("terminated", np.zeros((4, 1))),
        ("obs", np.zeros((4, 3))),
        ("obs", np.zeros(2)),
        ("obs", 1.0),
    ],
)
def test_extend_wrong_shape(buf, field, value):
    info = assert_rejected(buf, ValueError, lambda: buf.extend(*replace(batch_args(), field, value)))
    message = str(info.value)
    assert field in message, message
    if field != "obs":
        assert str(np.shape(value)).replace(" ", "") in message.replace(" ", ""), message


def test_extend_shape_message_names_both_shapes(buf):
    info = assert_rejected(
        buf, ValueError, lambda: buf.extend(*replace(batch_args(), "act", np.zeros((3, 1))))
    )
    assert "(4, 1)" in str(info.value)
    assert "(3, 1)" in str(info.value)


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("row", [0, 3])
def test_extend_one_bad_row_writes_nothing(buf, field, row):
    """The whole batch is checked before any row is written: len and contents unchanged."""
    args = [np.array(a, dtype=np.float64) for a in batch_args()]
    args[FIELDS.index(field)][row] = 0.5 if field == "terminated" else math.nan
    assert_rejected(buf, ValueError, lambda: buf.extend(*args))


@pytest.mark.parametrize("field", FIELDS)
def test_extend_wrong_type(buf, field):
    args = list(batch_args())
    args[FIELDS.index(field)] = np.full(np.shape(args[FIELDS.index(field)]), "x")
    assert_rejected(buf, TypeError, lambda: buf.extend(*args))


def test_extend_on_empty_buffer_rejected_keeps_it_empty():
    b = PrioritizedReplayBuffer(5, 2, 1, seed=0)
    args = [np.array(a) for a in batch_args()]
    args[0][2, 1] = math.inf
    with pytest.raises(ValueError, match="obs"):
        b.extend(*args)
    assert len(b) == 0
    assert b.total_priority == 0.0
    assert b.add(*GOOD) == 0


# ---------------------------------------------------------------- sample


@pytest.mark.parametrize("batch_size", [0, -1, -(2**40)])
def test_sample_nonpositive_batch_size(buf, batch_size):
    assert_rejected(buf, ValueError, lambda: buf.sample(batch_size))


@pytest.mark.parametrize("batch_size", [1.0, 2.5, "3", None, True, np.float64(4)], ids=repr)
def test_sample_batch_size_not_an_integer(buf, batch_size):
    assert_rejected(buf, TypeError, lambda: buf.sample(batch_size))


@pytest.mark.parametrize("beta", [-1e-12, -1.0, 1.0000001, 2.0, math.nan, math.inf, -math.inf])
def test_sample_beta_outside_unit_interval(buf, beta):
    info = assert_rejected(buf, ValueError, lambda: buf.sample(4, beta=beta))
    assert "beta" in str(info.value)


def test_sample_beta_not_a_number(buf):
    assert_rejected(buf, TypeError, lambda: buf.sample(4, beta="0.5"))


@pytest.mark.parametrize("kind", KINDS)
def test_sample_empty_buffer(kind):
    b = kind(5, 1, 1, seed=0)
    with pytest.raises(ValueError, match="empty"):
        b.sample(1)
    assert len(b) == 0


def test_sample_all_priorities_zero(pbuf):
    pbuf.update_priorities(np.arange(13), np.zeros(13))
    assert pbuf.total_priority == 0.0
    assert_rejected(pbuf, ValueError, lambda: pbuf.sample(3))
    pbuf.update_priorities([4], [1.0])
    assert set(pbuf.sample(10).indices) == {4}


def test_sample_numpy_integer_batch_size_is_fine(buf):
    assert len(buf.sample(np.int32(5))) == 5
    assert len(buf.sample(np.uint64(3))) == 3


# ---------------------------------------------------------------- update_priorities


def test_update_priorities_shape_mismatch_names_field_and_shapes(buf):
    info = assert_rejected(buf, ValueError, lambda: buf.update_priorities([0, 1, 2], [1.0, 2.0]))
    message = str(info.value)
    for part in ("priorities", "(3,)", "(2,)"):
        assert part in message, message


def test_update_priorities_generations_shape_mismatch(buf):
    info = assert_rejected(
        buf, ValueError, lambda: buf.update_priorities([0, 1], [1.0, 2.0], generations=[1])
    )
    message = str(info.value)
    for part in ("generations", "(2,)", "(1,)"):
        assert part in message, message


@pytest.mark.parametrize(
    ("indices", "priorities"),
    [([[0, 1]], [[1.0, 2.0]]), (0, 1.0), ([0, 1], 1.0), ([0, 1], [[1.0, 2.0]])],
)
def test_update_priorities_wrong_dimensions(buf, indices, priorities):
    assert_rejected(buf, ValueError, lambda: buf.update_priorities(indices, priorities))


@pytest.mark.parametrize(
    ("indices", "priorities", "generations"),
    [
        ([0.0, 1.0], [1.0, 2.0], None),
        ([True, False], [1.0, 2.0], None),
        (["0"], [1.0], None),
        ([0], ["1"], None),
        ([0], [1j], None),
        ([0], [None], None),
        ([0], [1.0], [1.5]),
        ("01", [1.0, 2.0], None),
    ],
)
def test_update_priorities_wrong_types(buf, indices, priorities, generations):
    assert_rejected(
        buf, TypeError, lambda: buf.update_priorities(indices, priorities, generations=generations)
    )


@pytest.mark.parametrize("index", [-1, 13, 14, 2**40, -(2**62)])
def test_update_priorities_index_out_of_range(buf, index):
    info = assert_rejected(buf, IndexError, lambda: buf.update_priorities([0, 1, index], [7.0, 8.0, 9.0]))
    assert str(index) in str(info.value)


def test_update_priorities_uint64_index_beyond_int64(buf):
    assert_rejected(buf, IndexError, lambda: buf.update_priorities(np.array([2**63 + 5], np.uint64), [1.0]))


def test_update_priorities_index_past_len_of_partly_filled():
    b = PrioritizedReplayBuffer(100, 2, 1, seed=1)
    b.extend(*transitions(10, (2,), (1,)))
    assert_rejected(b, IndexError, lambda: b.update_priorities([10], [1.0]))
    assert_rejected(b, IndexError, lambda: b.priorities([10]))
    assert_rejected(b, IndexError, lambda: b.priorities([-1]))
    empty = PrioritizedReplayBuffer(5, 1, 1)
    with pytest.raises(IndexError):
        empty.update_priorities([0], [1.0])
    empty.update_priorities([], [])  # nothing to do is fine
    assert len(empty) == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_update_priorities_non_finite(buf, bad):
    info = assert_rejected(buf, ValueError, lambda: buf.update_priorities([0, 1, 2], [50.0, 60.0, bad]))
    assert "finite" in str(info.value)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_update_priorities_non_finite_even_when_stale(pbuf, bad):
    assert_rejected(pbuf, ValueError, lambda: pbuf.update_priorities([0, 1], [2.0, bad], generations=[0, 0]))


def test_update_priorities_too_large_for_the_tree(pbuf):
    """alpha = 1: |delta| = 1e308 would overflow the sum; the whole call is rejected
    (the valid entries before it are not applied, the max priority does not move)."""
    info = assert_rejected(pbuf, ValueError, lambda: pbuf.update_priorities([0, 1, 2], [40.0, -50.0, 1e308]))
    assert "too large" in str(info.value)
    assert pbuf.max_priority == 5.0


def test_update_priorities_too_large_after_alpha():
    b = PrioritizedReplayBuffer(4, 1, 1, alpha=3.0, eps=0.0, seed=0)
    b.extend(*transitions(4, (1,), (1,)))
    assert_rejected(b, ValueError, lambda: b.update_priorities([1], [1e103]))  # 1e309: inf
    b.update_priorities([1], [1e100])  # 1e300 still fits 4 slots
    assert b.priorities([1])[0] == pytest.approx(1e300, rel=1e-14)
    assert math.isfinite(b.total_priority)


def test_update_priorities_large_values_fine_when_alpha_small():
    b = PrioritizedReplayBuffer(4, 1, 1, alpha=0.5, seed=0)
    b.extend(*transitions(4, (1,), (1,)))
    b.update_priorities([0, 1], [1e308, -1e308])
    assert b.max_priority == 1e308
    assert b.add([0.0], [0.0], 0.0, [0.0], False) == 0
    assert math.isfinite(b.total_priority)


def test_validation_order(pbuf):
    """Shapes first, then the index range, then finiteness, then the size limit."""
    assert_rejected(pbuf, ValueError, lambda: pbuf.update_priorities([0, 99], [1.0]))  # shape before range
    assert_rejected(pbuf, TypeError, lambda: pbuf.update_priorities([0.5, 99], [math.nan, 1.0]))  # type first
    assert_rejected(
        pbuf, IndexError, lambda: pbuf.update_priorities([0, 99], [math.nan, 1e308])
    )  # range before nan
    info = assert_rejected(pbuf, ValueError, lambda: pbuf.update_priorities([0, 1], [1e308, math.nan]))
    assert "finite" in str(info.value)  # nan anywhere before the size limit


def test_rejected_update_with_duplicates_and_generations_changes_nothing(pbuf):
    batch = pbuf.sample(20)
    assert_rejected(
        pbuf,
        ValueError,
        lambda: pbuf.update_priorities(
            batch.indices, np.r_[np.arange(19.0), math.nan], generations=batch.generations
        ),
    )


@pytest.mark.parametrize("kind", KINDS)
def test_uniform_and_prioritized_validate_the_same(kind):
    b = kind(6, 1, 1, seed=3)
    b.extend(*transitions(6, (1,), (1,)))
    assert_rejected(b, IndexError, lambda: b.update_priorities([6], [1.0]))
    assert_rejected(b, ValueError, lambda: b.update_priorities([0], [math.nan]))
    assert_rejected(b, ValueError, lambda: b.update_priorities([0, 1], [1.0]))
    assert_rejected(b, TypeError, lambda: b.update_priorities([0.0], [1.0]))


def test_uniform_update_priorities_is_ignored():
    from reference_model import assert_same_batch, assert_same_state, state_of, twin_of

    b = ReplayBuffer(6, 1, 1, seed=3)
    b.extend(*transitions(6, (1,), (1,)))
    before, twin = state_of(b), twin_of(b)
    b.update_priorities([0, 1, 1], [1e300, -5.0, 0.0], generations=[1, 1, 0])
    assert_same_state(before, state_of(b))
    assert_same_batch(b.sample(50), twin.sample(50))


# ---------------------------------------------------------------- constructors


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    ("args", "kwargs", "exception"),
    [
        ((0, 1, 1), {}, ValueError),
        ((-5, 1, 1), {}, ValueError),
        ((1.5, 1, 1), {}, TypeError),
        (("10", 1, 1), {}, TypeError),
        ((None, 1, 1), {}, TypeError),
        ((True, 1, 1), {}, TypeError),
        ((10, 0, 1), {}, ValueError),
        ((10, 1, -1), {}, ValueError),
        ((10, (2, 0), 1), {}, ValueError),
        ((10, "3", 1), {}, TypeError),
        ((10, 1.5, 1), {}, TypeError),
        ((10, None, 1), {}, TypeError),
        ((10, (2, 1.5), 1), {}, TypeError),
        ((10, 1, {"a": 1}), {}, TypeError),
        ((10, 1, 1), {"seed": -1}, ValueError),
        ((10, 1, 1), {"seed": 2**64}, ValueError),
        ((10, 1, 1), {"seed": 1.5}, TypeError),
        ((10, 1, 1), {"seed": "1"}, TypeError),
    ],
)
def test_constructor_rejects(kind, args, kwargs, exception):
    with pytest.raises(exception):
        kind(*args, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"alpha": -0.1}, "alpha"),
        ({"alpha": math.nan}, "alpha"),
        ({"alpha": math.inf}, "alpha"),
        ({"eps": -1e-12}, "eps"),
        ({"eps": math.nan}, "eps"),
        ({"eps": math.inf}, "eps"),
    ],
)
def test_prioritized_constructor_rejects_alpha_and_eps(kwargs, name):
    with pytest.raises(ValueError, match=name):
        PrioritizedReplayBuffer(10, 1, 1, **kwargs)


@pytest.mark.parametrize(
    ("capacity", "alpha", "eps"), [(10, 400.0, 10.0), (10, 1e9, 1e-6), (1000, 295.0, 10.0)]
)
def test_alpha_and_eps_whose_new_priority_cannot_be_summed_are_rejected(capacity, alpha, eps):
    """New transitions get (1 + eps) ** alpha; where that is inf (or too large to sum
    capacity of them) the buffer once stored inf, sampled only the last slot and
    returned NaN weights. The constructor must refuse the pair instead."""
    assert stored_priority(1.0, alpha, eps) > priority_limit(capacity)
    with pytest.raises(ValueError, match="alpha"):
        PrioritizedReplayBuffer(capacity, 1, 1, alpha=alpha, eps=eps)


@given(
    capacity=st.integers(1, 40),
    alpha=st.floats(0.0, 2000.0),
    eps=st.floats(0.0, 1e3),
    beta=st.floats(0.0, 1.0),
)
def test_every_accepted_alpha_and_eps_gives_finite_totals_and_weights(capacity, alpha, eps, beta):
    try:
        buf = PrioritizedReplayBuffer(capacity, 1, 1, alpha=alpha, eps=eps, seed=0)
    except ValueError:
        assert stored_priority(1.0, alpha, eps) > priority_limit(capacity)
        return
    buf.extend(*transitions(capacity, (1,), (1,)))
    assert math.isfinite(buf.total_priority)
    assert buf.total_priority > 0
    batch = buf.sample(2 * capacity, beta=beta)
    assert np.all((batch.weights >= 0) & (batch.weights <= 1))
    np.testing.assert_array_equal(
        batch.indices, np.repeat(np.arange(capacity), 2)
    )  # equal priorities, stratified


def test_prioritized_constructor_limits_are_inclusive():
    b = PrioritizedReplayBuffer(10, 1, 1, alpha=0.0, eps=0.0)
    assert (b.alpha, b.eps) == (0.0, 0.0)
    assert PrioritizedReplayBuffer(10, 1, 1, seed=2**64 - 1).capacity == 10


def test_uniform_constructor_takes_no_alpha():
    with pytest.raises(TypeError):
        ReplayBuffer(10, 1, 1, alpha=0.5)  # type: ignore[call-arg]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    ("capacity", "obs_shape"), [(10**12, 1), (10**6, (10**6, 10**6)), (1, (2**40, 2**40))]
)
def test_too_large_for_memory(kind, capacity, obs_shape):
    with pytest.raises(MemoryError, match=r"needs [0-9,.]+ (bytes|KiB|MiB|GiB)|more than 2\^64 bytes|can never fit"):
        kind(capacity, obs_shape, 1)


@pytest.mark.slow
def test_astronomical_capacity_is_a_memory_error_not_a_hang():
    """Capacities past 4**31 once sent the sum tree's depth computation into an
    endless loop (4**d overflowed); they must fail fast with MemoryError. Run in
    a subprocess so that a regression fails on the timeout instead of hanging."""
    code = (
        "import pe_ddpg\n"
        "for kind in (pe_ddpg.PrioritizedReplayBuffer, pe_ddpg.ReplayBuffer):\n"
        "    for capacity in (4**31, 4**31 + 1, 2**63 - 1):\n"
        "        try:\n"
        "            kind(capacity, 1, 1)\n"
        "        except MemoryError as error:\n"
        "            assert 'bytes' in str(error), error\n"
        "        else:\n"
        "            raise AssertionError(f'{kind.__name__}({capacity}) did not raise MemoryError')\n"
        "print('ok')\n"
    )
    # The timeout only bounds a hang: importing pe_ddpg (torch with it) under tools/sanitize.sh's AddressSanitizer
    # alone takes half a minute on a loaded 2-core machine.
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
