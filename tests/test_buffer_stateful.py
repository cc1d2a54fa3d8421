"""A hypothesis state machine: random programs of add / extend / sample /
update_priorities / priorities / save-load / pickle, run on the engine and on
the pure-Python model of tests/reference_model.py side by side.

After every step the engine must agree with the model on len, cursor, every
stored transition, every generation, every stored priority, the max priority
and the total. Every batch must hold the model's transitions and generations
at its indices, draw only slots of positive model probability, lie in its
strata, and carry the model's closed-form weights. Every bad input must raise
the exception the model predicts and change nothing.

Example counts come from the hypothesis profile (tests/conftest.py,
HYPOTHESIS_PROFILE=ci|dev|long).
"""

from __future__ import annotations

import math
import pickle
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule
from pe_ddpg import PrioritizedReplayBuffer, ReplayBuffer
from reference_model import (
    FLOAT32_TINY,
    ReferenceBuffer,
    assert_rejected,
    assert_same_batch,
    assert_same_state,
    can_sample,
    relative_error,
    state_of,
)

FIELDS = ("obs", "act", "reward", "next_obs", "terminated")
values = st.floats(-1e6, 1e6, allow_nan=False)
deltas = st.one_of(
    st.floats(-1e3, 1e3, allow_nan=False),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, -1e-6, 1e100, -1e150, 1e300, -1e308]),
)
ADD_DEFECTS = ["nan", "inf", "beyond_float32", "shape", "string", "flag"]
EXTEND_DEFECTS = ["nan", "inf", "flag", "rows", "string", "no_batch_dim"]
UPDATE_DEFECTS = ["nan", "inf", "index_high", "index_negative", "shape", "float_indices", "generations_shape"]


def as_form(array: np.ndarray, form: str):
    if form == "list":
        return array.tolist()
    if form == "float32":
        return array.astype(np.float32)
    return array  # float64


class BufferMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.directory = Path(tempfile.mkdtemp(prefix="pe_ddpg_stateful_"))
        self.buf = None
        self.model: ReferenceBuffer | None = None
        self.last_batch: tuple[np.ndarray, np.ndarray] | None = None

    def teardown(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)

    @initialize(
        prioritized=st.booleans(),
        capacity=st.integers(1, 9),
        obs_shape=st.sampled_from([(), (1,), (2,), (2, 2)]),
        act_shape=st.sampled_from([(), (1,), (3,)]),
        alpha=st.sampled_from([0.0, 0.5, 0.6, 1.0, 2.0]),
        eps=st.sampled_from([0.0, 1e-6, 0.1]),
        seed=st.integers(0, 2**64 - 1),
        data=st.data(),
    )
    def create(self, prioritized, capacity, obs_shape, act_shape, alpha, eps, seed, data):
        if prioritized:
            self.buf = PrioritizedReplayBuffer(
                capacity, obs_shape, act_shape, alpha=alpha, eps=eps, seed=seed
            )
        else:
            self.buf = ReplayBuffer(capacity, obs_shape, act_shape, seed=seed)
        self.model = ReferenceBuffer(
            capacity, obs_shape, act_shape, alpha=alpha, eps=eps, prioritized=prioritized
        )
        # Most programs start from some stored transitions, so that short programs sample too.
        rows = data.draw(st.integers(0, 2 * capacity + 1))
        fields = self.draw_transitions(data, rows=rows)
        # Step counts from 1 to 2^16, or none at all (1 each).
        steps = data.draw(st.none() | st.lists(st.integers(1, 2**16), min_size=rows, max_size=rows))
        assert self.buf.extend(*fields, steps=steps).tolist() == self.model.extend(*fields, steps)

    # ------------------------------------------------------------ drawing inputs

    def draw_field(self, data, shape: tuple[int, ...], rows: int | None, flag: bool = False):
        full = shape if rows is None else (rows, *shape)
        count = int(np.prod(full, dtype=np.int64))
        if flag:
            raw = np.array(
                data.draw(st.lists(st.sampled_from([0.0, 1.0]), min_size=count, max_size=count))
            ).reshape(full)
            if rows is None and data.draw(st.booleans()):
                return bool(raw)
        else:
            raw = np.array(
                data.draw(st.lists(values, min_size=count, max_size=count)), dtype=np.float64
            ).reshape(full)
            if rows is None and shape == () and data.draw(st.booleans()):
                return float(raw)
        # (an empty list would lose the trailing dimensions of an empty batch)
        return as_form(
            raw,
            data.draw(
                st.sampled_from(["list", "float32", "float64"] if raw.size else ["float32", "float64"])
            ),
        )

    def draw_transitions(self, data, rows: int | None) -> list:
        m = self.model
        shapes = [m.obs_shape, m.act_shape, (), m.obs_shape, ()]
        return [
            self.draw_field(data, shape, rows, flag=(name == "terminated"))
            for name, shape in zip(FIELDS, shapes, strict=True)
        ]

    @staticmethod
    def poison(value, bad, row: int | None = None):
        """value with its first element (of row `row`, if given) replaced by bad."""
        array = np.array(value, dtype=np.float64)
        if array.ndim == 0:
            return bad
        target = array[row] if row is not None else array
        if target.size == 0:
            return value
        if target.ndim == 0:  # a row of a batch of scalars
            array[row] = bad
        else:
            target.reshape(-1)[0] = bad  # a view: writes into array
        return array

    # ------------------------------------------------------------ rules

    @precondition(lambda self: self.buf is not None)
    @rule(data=st.data(), defect=st.one_of(st.none(), st.sampled_from(ADD_DEFECTS)))
    def add(self, data, defect):
        fields = self.draw_transitions(data, rows=None)
        if defect is not None:
            k = data.draw(st.integers(0, 4))
            if defect in ("nan", "inf", "beyond_float32"):
                k = data.draw(st.integers(0, 3))
                fields[k] = self.poison(
                    fields[k], {"nan": math.nan, "inf": -math.inf, "beyond_float32": 3e38 * 2}[defect]
                )
            elif defect == "shape":
                fields[k] = np.zeros((*np.shape(fields[k]), 2))
            elif defect == "string":
                fields[k] = "0.5" if k in (2, 4) else np.full(np.shape(fields[k]), "x")
            elif defect == "flag":
                fields[4] = data.draw(st.sampled_from([2, -1, 0.5, math.nan]))
        expected = self.model.predict_add(*fields)
        event(f"add: {defect} -> {getattr(expected, '__name__', 'ok')}")
        assert defect is not None or expected is None, "the machine drew an invalid add without a defect"
        if expected is None:
            assert self.buf.add(*fields) == self.model.add(*fields)
        else:
            assert_rejected(self.buf, expected, lambda: self.buf.add(*fields))

    @precondition(lambda self: self.buf is not None)
    @rule(data=st.data(), defect=st.one_of(st.none(), st.sampled_from(EXTEND_DEFECTS)))
    def extend(self, data, defect):
        rows = data.draw(st.integers(0, 2 * self.model.capacity + 2))
        fields = self.draw_transitions(data, rows=rows)
        if defect is not None:
            k = data.draw(st.integers(0, 4))
            if defect in ("nan", "inf") and rows:
                k = data.draw(st.integers(0, 3))
                fields[k] = self.poison(
                    fields[k],
                    math.nan if defect == "nan" else math.inf,
                    row=data.draw(st.integers(0, rows - 1)),
                )
            elif defect == "flag" and rows:
                flags = np.array(fields[4], dtype=np.float64)
                flags[data.draw(st.integers(0, rows - 1))] = 0.5
                fields[4] = flags
            elif defect == "rows":
                k = data.draw(st.integers(1, 4))
                shape = np.shape(fields[k])
                fields[k] = np.zeros((shape[0] + 1, *shape[1:]))
            elif defect == "string":
                fields[k] = np.full(np.shape(fields[k]), "s") if rows else "s"
            elif defect == "no_batch_dim":
                fields[0] = 1.0
        expected = self.model.predict_extend(*fields)
        event(f"extend: {defect} -> {getattr(expected, '__name__', 'ok')}")
        assert defect is not None or expected is None, "the machine drew an invalid extend without a defect"
        if expected is None:
            slots = self.buf.extend(*fields)
            assert slots.dtype == np.int64
            assert slots.tolist() == self.model.extend(*fields)
        else:
            assert_rejected(self.buf, expected, lambda: self.buf.extend(*fields))

    @precondition(lambda self: self.buf is not None)
    @rule(
        batch_size=st.one_of(st.integers(1, 40), st.sampled_from([0, -3])),
        beta=st.one_of(
            st.sampled_from([0.0, 0.4, 1.0]), st.floats(0.0, 1.0), st.sampled_from([-0.25, 1.5, math.nan])
        ),
    )
    def sample(self, batch_size, beta):
        m = self.model
        expected = m.predict_sample(batch_size, beta)
        kind = "prioritized" if m.prioritized else "uniform"
        event(f"sample ({kind}) -> {getattr(expected, '__name__', 'ok')}")
        if expected is not None:
            assert_rejected(self.buf, expected, lambda: self.buf.sample(batch_size, beta=beta))
            return
        batch = self.buf.sample(batch_size, beta=beta)
        self.verify_batch(batch, batch_size, beta)
        self.last_batch = (batch.indices, batch.generations)

    @precondition(lambda self: self.buf is not None)
    @rule(
        data=st.data(),
        from_batch=st.booleans(),
        with_generations=st.booleans(),
        defect=st.one_of(st.none(), st.sampled_from(UPDATE_DEFECTS)),
    )
    def update_priorities(self, data, from_batch, with_generations, defect):
        m = self.model
        if from_batch and self.last_batch is not None:
            indices, generations = (a.copy() for a in self.last_batch)
            if np.any(indices >= m.size):  # cannot happen: the buffer never shrinks
                raise AssertionError("a batch index past len")
        else:
            n = data.draw(st.integers(0, 12))
            indices = np.array(
                data.draw(st.lists(st.integers(0, max(m.size - 1, 0)), min_size=n, max_size=n))
                if m.size
                else [],
                dtype=np.int64,
            )
            # the current generation, or one that is off (a stale entry)
            generations = np.array(
                [m.generations[i] - data.draw(st.sampled_from([0, 0, 1])) for i in indices], dtype=np.int64
            )
        priorities = np.array(
            data.draw(st.lists(deltas, min_size=len(indices), max_size=len(indices))), dtype=np.float64
        )
        gens = generations if with_generations else None
        if defect == "nan" and len(indices):
            priorities[data.draw(st.integers(0, len(indices) - 1))] = math.nan
        elif defect == "inf" and len(indices):
            priorities[data.draw(st.integers(0, len(indices) - 1))] = -math.inf
        elif defect == "index_high":
            indices = np.append(indices, m.size + data.draw(st.integers(0, 3)))
            priorities = np.append(priorities, 1.0)
            generations = np.append(generations, 1)
            gens = generations if with_generations else None
        elif defect == "index_negative":
            indices = np.append(indices, -data.draw(st.integers(1, 3)))
            priorities = np.append(priorities, 1.0)
            generations = np.append(generations, 1)
            gens = generations if with_generations else None
        elif defect == "shape":
            priorities = np.append(priorities, 1.0)
        elif defect == "float_indices":
            indices = indices.astype(np.float64) + 0.5
        elif defect == "generations_shape":
            gens = np.append(generations, 1)
        form = data.draw(st.sampled_from(["array", "list"]))
        args = (
            (indices, priorities, gens)
            if form == "array"
            else (indices.tolist(), priorities.tolist(), None if gens is None else gens.tolist())
        )
        expected = m.predict_update(*args)
        event(f"update: {defect} -> {getattr(expected, '__name__', 'ok')}")
        if gens is not None and expected is None:
            stale = sum(m.generations[int(i)] != int(g) for i, g in zip(indices, gens, strict=True))
            event(f"update with generations: {'some stale' if stale else 'none stale'}")
        if expected is None:
            self.buf.update_priorities(args[0], args[1], generations=args[2])
            m.update(indices, priorities, gens)
        else:
            assert_rejected(
                self.buf, expected, lambda: self.buf.update_priorities(args[0], args[1], generations=args[2])
            )

    @precondition(lambda self: self.buf is not None and self.model.prioritized)
    @rule(data=st.data())
    def read_priorities(self, data):
        m = self.model
        indices = data.draw(st.lists(st.integers(-2, m.size + 1), max_size=6))
        if all(0 <= i < m.size for i in indices):
            np.testing.assert_array_equal(
                self.buf.priorities(indices), [self.buf.priorities()[i] for i in indices]
            )
            np.testing.assert_allclose(
                self.buf.priorities(indices), [m.priorities[i] for i in indices], rtol=1e-14, atol=0
            )
        else:
            assert_rejected(self.buf, IndexError, lambda: self.buf.priorities(indices))

    @precondition(lambda self: self.buf is not None)
    @rule(method=st.sampled_from(["file", "pickle"]), batch_size=st.integers(1, 20))
    def round_trip(self, method, batch_size):
        kind = type(self.buf)
        if method == "file":
            path = self.directory / "buffer.pedb"
            self.buf.save(path)
            clone = kind.load(path)
        else:
            clone = pickle.loads(pickle.dumps(self.buf))
        assert type(clone) is kind
        assert_same_state(state_of(self.buf), state_of(clone))
        if can_sample(self.buf):
            assert_same_batch(self.buf.sample(batch_size, beta=0.4), clone.sample(batch_size, beta=0.4))
        self.buf = clone

    # ------------------------------------------------------------ checks

    def verify_batch(self, batch, batch_size: int, beta: float) -> None:
        """A batch agrees with the model: live slots of positive probability, in their
        strata (prioritized), the closed-form weights, the stored rows and generations."""
        m = self.model
        indices = batch.indices
        assert indices.dtype == np.int64
        assert indices.shape == (batch_size,)
        assert np.all((indices >= 0) & (indices < m.size))
        if m.rank:  # stratified over the ranks: in rank order, every rank of positive probability
            assert np.all(np.diff(m.ranks()[indices]) >= 0)
            m.check_stratified(indices)
        elif m.prioritized:
            assert np.all(np.diff(indices) >= 0)
            assert all(m.priorities[i] > 0 for i in indices), "drew a slot of model probability 0"
            m.check_stratified(indices)
        assert batch.weights.dtype == np.float32
        np.testing.assert_allclose(batch.weights, m.weights(indices, beta), rtol=1e-6, atol=FLOAT32_TINY)
        for k, i in enumerate(indices):
            obs, act, reward, next_obs, terminated, steps = m.rows[i]
            np.testing.assert_array_equal(batch.obs[k], obs)
            np.testing.assert_array_equal(batch.act[k], act)
            assert batch.reward[k] == reward
            np.testing.assert_array_equal(batch.next_obs[k], next_obs)
            assert batch.terminated[k] == terminated
            assert batch.steps[k] == steps
            assert batch.generations[k] == m.generations[i]

    # ------------------------------------------------------------ invariants

    @invariant()
    def agrees_with_model(self):
        if self.buf is None:
            return
        m, buf = self.model, self.buf
        assert len(buf) == m.size
        assert buf.capacity == m.capacity
        state = buf._export_state()
        assert (state["size"], state["cursor"]) == (m.size, m.cursor)
        np.testing.assert_array_equal(state["generations"], m.generations[: m.size])
        # the stored rows, in the documented order obs | act | reward | next_obs | terminated, and the step counts
        expected_rows = [
            np.concatenate([np.ravel(obs), np.ravel(act), [reward], np.ravel(next_obs), [terminated]]).astype(
                np.float32
            )
            for obs, act, reward, next_obs, terminated, _ in m.rows[: m.size]
        ]
        np.testing.assert_array_equal(state["steps"], [row[-1] for row in m.rows[: m.size]])
        np.testing.assert_array_equal(
            state["rows"], np.array(expected_rows, dtype=np.float32).reshape(state["rows"].shape)
        )
        if m.rank:
            np.testing.assert_array_equal(buf.priorities(), m.live_priorities())
            np.testing.assert_array_equal(buf.ranks(), m.ranks())
            assert buf.max_priority == m.max_priority
        elif m.prioritized:
            np.testing.assert_allclose(buf.priorities(), m.live_priorities(), rtol=1e-14, atol=0)
            assert buf.max_priority == m.max_priority
            total = m.total()
            assert buf.total_priority == total or relative_error(buf.total_priority, total) < 1e-12

    @invariant()
    def samples_agree_with_model(self):
        """A batch after every step (this advances only the RNG, which the model leaves alone)."""
        if self.buf is None or self.model.predict_sample(1, 0.0) is not None:
            return
        self.checks = getattr(self, "checks", 0) + 1
        beta = (0.0, 0.4, 1.0, 0.77)[self.checks % 4]
        batch_size = 2 * self.model.capacity + 1
        self.verify_batch(self.buf.sample(batch_size, beta=beta), batch_size, beta)


# The profile loaded in tests/conftest.py (max_examples, stateful_step_count) applies.
BufferMachine.TestCase.settings = settings(deadline=None)
# The slow tier (python -m pytest -m slow): long random programs against the reference model.
TestBufferMachine = pytest.mark.slow(BufferMachine.TestCase)
