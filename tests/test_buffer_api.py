"""The public API of both buffers: construction, add/extend as a ring, what a
batch holds (shapes, dtypes, contents, fresh arrays), and the accepted input forms."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pe_ddpg
import pytest
from pe_ddpg import Batch, BufferFileError, PrioritizedReplayBuffer, ReplayBuffer
from reference_model import transitions

KINDS = [PrioritizedReplayBuffer, ReplayBuffer]


def contents(buf) -> dict[str, np.ndarray]:
    """Every filled slot, in slot order, read through sample().

    Prioritized: all priorities made equal, then a batch of len draws each slot
    exactly once. Uniform: draws until every slot was seen.
    """
    size = len(buf)
    if isinstance(buf, PrioritizedReplayBuffer):
        buf.update_priorities(np.arange(size), np.ones(size))
        batch = buf.sample(size)
        np.testing.assert_array_equal(batch.indices, np.arange(size))
        return {
            name: getattr(batch, name)
            for name in ("obs", "act", "reward", "next_obs", "terminated", "generations")
        }
    found: dict[int, tuple] = {}
    for _ in range(100):
        if len(found) == size:
            break
        batch = buf.sample(20 * size)
        for k, i in enumerate(batch.indices):
            found[int(i)] = tuple(
                getattr(batch, name)[k]
                for name in ("obs", "act", "reward", "next_obs", "terminated", "generations")
            )
    assert len(found) == size, "uniform draws missed a slot 100 times in a row"
    return {
        name: np.array([found[i][j] for i in range(size)])
        for j, name in enumerate(("obs", "act", "reward", "next_obs", "terminated", "generations"))
    }


def expected_rows(ids: np.ndarray, obs_shape, act_shape) -> dict[str, np.ndarray]:
    n = len(ids)
    out_obs = np.broadcast_to(ids.reshape((n,) + (1,) * len(obs_shape)), (n, *obs_shape)).astype(np.float32)
    out_act = np.broadcast_to(-ids.reshape((n,) + (1,) * len(act_shape)), (n, *act_shape)).astype(np.float32)
    return {
        "obs": out_obs,
        "act": out_act,
        "reward": (ids + 0.25).astype(np.float32),
        "next_obs": out_obs + np.float32(0.5),
        "terminated": (ids % 2).astype(np.float32),
    }


def test_package_exports():
    assert pe_ddpg.PrioritizedReplayBuffer is PrioritizedReplayBuffer
    assert pe_ddpg.ReplayBuffer is ReplayBuffer
    assert pe_ddpg.Batch is Batch
    assert issubclass(BufferFileError, ValueError)
    for name in pe_ddpg.__all__:  # every public name resolves, and dir() lists it
        assert getattr(pe_ddpg, name) is not None and name in dir(pe_ddpg)
    with pytest.raises(AttributeError, match="has no attribute 'PrioritisedReplayBuffer'"):
        pe_ddpg.PrioritisedReplayBuffer  # noqa: B018


def test_the_buffers_and_the_replay_shards_import_without_torch():
    # A fresh interpreter: this one has imported torch already.
    code = ("import sys; from pe_ddpg import PrioritizedReplayBuffer, Config; import pe_ddpg.distributed.shard; "
            "PrioritizedReplayBuffer(8, 3, 1); print(sorted(m for m in ('torch', 'gymnasium') if m in sys.modules))")
    found = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=600)
    assert found.stdout.strip() == "[]", found.stdout
    # The functions' modules imported first leave the functions exported: no module shares a public name. (The
    # timeouts are for a hang: under the sanitizer lane's instrumented build, importing torch alone can take minutes.)
    code = ("import types, pe_ddpg.training, pe_ddpg.evaluation; from pe_ddpg import train, evaluate; "
            "print([isinstance(f, types.FunctionType) for f in (train, evaluate, pe_ddpg.train)])")
    found = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=600)
    assert found.stdout.strip() == "[True, True, True]", found.stdout


def test_no_module_of_the_package_shares_a_name_it_exports():
    package = Path(pe_ddpg.__file__).parent
    modules = {path.stem for path in package.glob("*.py")} | {path.name for path in package.iterdir() if path.is_dir()}
    assert modules & set(pe_ddpg.__all__) == set()


@pytest.mark.parametrize("kind", KINDS)
def test_properties(kind):
    buf = kind(10, 3, [2, 2], seed=0)
    assert buf.capacity == 10
    assert buf.obs_shape == (3,)
    assert isinstance(buf.obs_shape, tuple)
    assert buf.act_shape == (2, 2)
    assert isinstance(buf.act_shape, tuple)
    assert len(buf) == 0
    assert kind.__name__ in repr(buf)
    scalar = kind(1, (), (), seed=0)
    assert scalar.obs_shape == ()
    assert scalar.act_shape == ()


def test_prioritized_properties():
    buf = PrioritizedReplayBuffer(10, 1, 1, alpha=0.3, eps=0.01)
    assert (buf.alpha, buf.eps, buf.max_priority, buf.total_priority) == (0.3, 0.01, 1.0, 0.0)
    assert buf.priorities().dtype == np.float64
    assert buf.priorities().shape == (0,)
    default = PrioritizedReplayBuffer(10, 1, 1)
    assert (default.alpha, default.eps) == (0.6, 1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_add_returns_slots_as_a_ring(kind):
    buf = kind(5, 2, 1, seed=0)
    slots = [buf.add([float(i), 0.0], [0.0], 0.0, [0.0, 0.0], False) for i in range(12)]
    assert slots == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1]
    assert all(type(s) is int for s in slots)
    assert len(buf) == 5


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    ("capacity", "first", "second"), [(7, 3, 2), (7, 5, 4), (7, 0, 7), (7, 2, 20), (1, 1, 3)]
)
def test_extend_is_a_ring(kind, capacity, first, second):
    obs_shape, act_shape = (2, 3), (1,)
    buf = kind(capacity, obs_shape, act_shape, seed=0)
    s1 = buf.extend(*transitions(first, obs_shape, act_shape))
    s2 = buf.extend(*transitions(second, obs_shape, act_shape, start=first))
    written = np.arange(first + second)
    assert s1.dtype == np.int64
    assert s2.dtype == np.int64
    np.testing.assert_array_equal(np.concatenate([s1, s2]), written % capacity)
    assert len(s2) == second  # more rows than capacity: slots repeat
    assert len(buf) == min(capacity, first + second)
    # each slot holds the last row written to it
    slot_ids = np.array([written[written % capacity == slot].max() for slot in range(len(buf))])
    got = contents(buf)
    for name, value in expected_rows(slot_ids.astype(np.float64), obs_shape, act_shape).items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    writes = np.array([(written % capacity == slot).sum() for slot in range(len(buf))])
    np.testing.assert_array_equal(got["generations"], writes)


@pytest.mark.parametrize("kind", KINDS)
def test_empty_extend(kind):
    buf = kind(4, 2, 1, seed=0)
    slots = buf.extend(np.zeros((0, 2)), np.zeros((0, 1)), np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    assert slots.shape == (0,)
    assert slots.dtype == np.int64
    assert len(buf) == 0
    buf.extend(*transitions(3, (2,), (1,)))
    buf.extend(np.zeros((0, 2)), np.zeros((0, 1)), [], np.zeros((0, 2)), [])
    assert len(buf) == 3
    assert buf.add([0, 0], [0], 0, [0, 0], 0) == 3


@pytest.mark.parametrize("kind", KINDS)
def test_batch_shapes_and_dtypes(kind):
    obs_shape, act_shape = (3, 2), (4,)
    buf = kind(50, obs_shape, act_shape, seed=1)
    buf.extend(*transitions(30, obs_shape, act_shape))
    batch = buf.sample(17)
    assert isinstance(batch, Batch)
    assert len(batch) == 17
    assert "17" in repr(batch)
    assert batch.obs.shape == (17, 3, 2)
    assert batch.next_obs.shape == (17, 3, 2)
    assert batch.act.shape == (17, 4)
    for name in ("reward", "terminated", "weights", "indices", "generations"):
        assert getattr(batch, name).shape == (17,), name
    for name in ("obs", "act", "reward", "next_obs", "terminated", "weights"):
        assert getattr(batch, name).dtype == np.float32, name
    assert batch.indices.dtype == np.int64
    assert batch.generations.dtype == np.int64
    assert set(np.unique(batch.terminated)) <= {0.0, 1.0}


@pytest.mark.parametrize("kind", KINDS)
def test_batch_rows_match_their_indices(kind):
    obs_shape, act_shape = (2,), (3,)
    buf = kind(40, obs_shape, act_shape, seed=2)
    buf.extend(*transitions(95, obs_shape, act_shape))  # wrapped: slot s holds the last id with id % 40 == s
    for _ in range(10):
        batch = buf.sample(64)
        ids = (batch.indices + 40 * np.where(batch.indices < 15, 2, 1)).astype(np.float64)
        for name, value in expected_rows(ids, obs_shape, act_shape).items():
            np.testing.assert_array_equal(getattr(batch, name), value, err_msg=name)
        np.testing.assert_array_equal(batch.generations, np.where(batch.indices < 15, 3, 2))


@pytest.mark.parametrize("kind", KINDS)
def test_batches_are_fresh_arrays(kind):
    buf = kind(10, 2, 1, seed=3)
    buf.extend(*transitions(10, (2,), (1,)))
    a = buf.sample(8)
    b = buf.sample(8)
    saved = {
        name: getattr(b, name).copy()
        for name in ("obs", "act", "reward", "next_obs", "terminated", "weights", "indices", "generations")
    }
    for name in saved:
        x = getattr(a, name)
        assert x.flags.writeable, name
        assert not np.shares_memory(x, getattr(b, name)), name
        x[...] = 99  # scribbling on one batch changes neither the other nor the buffer
    for name, value in saved.items():
        np.testing.assert_array_equal(getattr(b, name), value)
    assert contents(buf)["obs"][:, 0].tolist() == list(range(10))


@pytest.mark.parametrize("kind", KINDS)
def test_accepted_input_forms_are_cast_to_float32(kind):
    buf = kind(20, 2, 1, seed=4)
    forms = [
        ([0.1, 0.2], [0.3], 0.4, [0.5, 0.6], False),  # lists and Python floats, bool flag
        (np.array([0.1, 0.2]), np.array([0.3]), np.float64(0.4), np.array([0.5, 0.6]), 0),  # float64
        (
            np.array([0.1, 0.2], np.float32),
            np.array([0.3], np.float32),
            np.float32(0.4),
            np.array([0.5, 0.6], np.float32),
            np.bool_(False),
        ),
        (np.array([1, 2]), np.array([3], np.int8), 4, np.array([5, 6], np.uint16), True),  # integers
        ((1.5, 2.5), (3.5,), np.array(4.5), (5.5, 6.5), np.array(1.0)),  # tuples, 0-d arrays
        (np.array([0.1, 0.2], np.float16), [0.3], np.array(0.4, np.float16), [0.5, 0.6], np.array(True)),
        (np.arange(4.0)[::2], [0.3], 0.4, [0.5, 0.6], 1.0),  # a non-contiguous view
    ]
    for k, form in enumerate(forms):
        assert buf.add(*form) == k
    got = contents(buf)
    for k, (obs, act, reward, next_obs, terminated) in enumerate(forms):
        np.testing.assert_array_equal(got["obs"][k], np.asarray(obs, np.float64).astype(np.float32))
        np.testing.assert_array_equal(got["act"][k], np.asarray(act, np.float64).astype(np.float32))
        assert got["reward"][k] == np.float32(float(reward))
        np.testing.assert_array_equal(got["next_obs"][k], np.asarray(next_obs, np.float64).astype(np.float32))
        assert got["terminated"][k] == float(terminated)


@pytest.mark.parametrize("kind", KINDS)
def test_scalar_shapes_take_python_floats(kind):
    buf = kind(4, (), (), seed=5)
    buf.add(0.5, -1.5, 2.0, 0.75, True)
    batch = buf.sample(2)
    assert batch.obs.shape == (2,)
    assert batch.act.shape == (2,)
    np.testing.assert_array_equal(batch.obs, [0.5, 0.5])
    np.testing.assert_array_equal(batch.act, [-1.5, -1.5])
    np.testing.assert_array_equal(batch.next_obs, [0.75, 0.75])


@pytest.mark.parametrize("kind", KINDS)
def test_extend_accepts_lists_and_other_dtypes(kind):
    buf = kind(10, 2, 1, seed=6)
    slots = buf.extend(
        [[1, 2], [3, 4]], [[5], [6]], [7.0, 8.0], np.array([[1, 2], [3, 4]], np.float16), [True, False]
    )
    np.testing.assert_array_equal(slots, [0, 1])
    got = contents(buf)
    np.testing.assert_array_equal(got["obs"], [[1, 2], [3, 4]])
    np.testing.assert_array_equal(got["act"], [[5], [6]])
    np.testing.assert_array_equal(got["reward"], [7, 8])
    np.testing.assert_array_equal(got["terminated"], [1, 0])


@pytest.mark.parametrize("kind", KINDS)
def test_inputs_are_copied(kind):
    buf = kind(4, 2, 1, seed=7)
    obs = np.array([1.0, 2.0], np.float32)
    batch_obs = np.ones((2, 2), np.float32)
    buf.add(obs, np.zeros(1, np.float32), 0.0, obs, False)
    buf.extend(
        batch_obs, np.zeros((2, 1), np.float32), np.zeros(2, np.float32), batch_obs, np.zeros(2, np.float32)
    )
    obs[:] = 50
    batch_obs[:] = 60
    got = contents(buf)
    np.testing.assert_array_equal(got["obs"], [[1, 2], [1, 1], [1, 1]])


@pytest.mark.parametrize("kind", KINDS)
def test_other_byte_orders_and_read_only_inputs(kind):
    buf = kind(6, 2, 1, seed=8)
    read_only = np.array([7.0, 8.0])
    read_only.flags.writeable = False
    buf.add(
        np.array([1.5, 2.5], ">f4"),
        np.array([3.0], ">f8"),
        np.array(4.0, ">f4"),
        np.array([5, 6], ">i4"),
        np.array(True),
    )
    buf.extend(
        np.array([[1, 2]], ">f4"),
        np.array([[3]], ">f8"),
        np.array([4], ">f4"),
        np.array([[5, 6]], ">i2"),
        np.array([0], ">f4"),
    )
    buf.add(read_only, [0.0], 0.0, read_only, 0)
    got = contents(buf)
    np.testing.assert_array_equal(got["obs"], [[1.5, 2.5], [1, 2], [7, 8]])
    np.testing.assert_array_equal(got["next_obs"], [[5, 6], [5, 6], [7, 8]])
    np.testing.assert_array_equal(got["terminated"], [1, 0, 0])
    # indices, priorities and generations in other integer and float types
    buf.update_priorities(
        np.array([0, 2], ">i8"), np.array([2.0, 3.0], ">f8"), generations=np.array([1, 1], np.int32)
    )
    if kind is PrioritizedReplayBuffer:
        p = buf.priorities(np.array([0, 2], np.uint8))
        np.testing.assert_allclose(p, (np.array([2.0, 3.0]) + buf.eps) ** buf.alpha, rtol=1e-15)
        np.testing.assert_array_equal(buf.priorities(np.array([0, 2], ">i8")), p)


def test_sample_at_returns_the_transitions_at_given_positions():
    # Priorities 1, 1, 2, 4 (alpha 1, eps 0): the ranges [0, 1), [1, 2), [2, 4), [4, 8) of a total of 8.
    buffer = PrioritizedReplayBuffer(8, 1, 1, alpha=1.0, eps=0.0, seed=0)
    slots = buffer.extend(np.arange(4.0).reshape(4, 1), np.zeros((4, 1)), np.zeros(4), np.zeros((4, 1)), np.zeros(4))
    buffer.update_priorities(slots, [1.0, 1.0, 2.0, 4.0])
    assert buffer.min_stored_priority == 1.0 and buffer.total_priority == 8.0
    batch = buffer.sample_at(np.array([0.0, 0.2, 0.3, 0.5, 0.99]), beta=1.0)
    assert batch.obs[:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 3.0]
    assert batch.indices.tolist() == [0, 1, 2, 3, 3] and batch.generations.tolist() == [1] * 5
    assert batch.weights.tolist() == [1.0, 1.0, 0.5, 0.25, 0.25]  # (p_min / p_i) ** beta, as sample() weighs
    uniform = ReplayBuffer(8, 1, 1, seed=0)
    uniform.extend(np.arange(4.0).reshape(4, 1), np.zeros((4, 1)), np.zeros(4), np.zeros((4, 1)), np.zeros(4))
    assert uniform.sample_at([0.0, 0.26, 0.74, 0.999]).indices.tolist() == [0, 1, 2, 3]
    assert len(uniform.sample_at([])) == 0 and len(PrioritizedReplayBuffer(4, 1, 1).sample_at([])) == 0
    assert PrioritizedReplayBuffer(4, 1, 1).min_stored_priority == float("inf")


@pytest.mark.parametrize(("positions", "message"), [
    ([0.5, 1.0], r"positions\[1\] = 1 is outside \[0, 1\)"),
    ([-0.25], r"positions\[0\] = -0.25 is outside"),
    ([float("nan")], r"positions\[0\] = nan is outside"),
    ([[0.5]], r"positions: expected a 1-D array"),
])
def test_sample_at_refuses_positions_outside_zero_one(positions, message):
    buffer = PrioritizedReplayBuffer(4, 1, 1, seed=0)
    buffer.add([0.0], [0.0], 0.0, [0.0], False)
    with pytest.raises(ValueError, match=message):
        buffer.sample_at(positions)
    with pytest.raises(ValueError, match="cannot sample from an empty buffer"):
        PrioritizedReplayBuffer(4, 1, 1).sample_at([0.5])
