"""The state machine of tests/test_buffer_stateful.py, run on the prioritization
variants: RankPrioritizedReplayBuffer and PrioritizedReplayBuffer with a
min_priority (LAP's rule), against the same reference model.

Every rule and invariant is the base machine's: after every step the engine
agrees with the model on len, cursor, rows, generations, stored priorities,
the max priority and (rank) every rank; every batch lies in its strata (of the
ranks, for the rank buffer) with the closed-form weights; every bad input
raises what the model predicts and changes nothing; save/load and pickle
continue identically.
"""

from __future__ import annotations

import pytest
from hypothesis import event, settings
from hypothesis import strategies as st
from hypothesis.stateful import initialize
from pe_ddpg import PrioritizedReplayBuffer, RankPrioritizedReplayBuffer
from reference_model import ReferenceBuffer
from test_buffer_stateful import BufferMachine


class VariantMachine(BufferMachine):
    @initialize(
        kind=st.sampled_from(["rank", "lap"]),
        capacity=st.integers(1, 9),
        obs_shape=st.sampled_from([(), (1,), (2,), (2, 2)]),
        act_shape=st.sampled_from([(), (1,), (3,)]),
        alpha=st.sampled_from([0.0, 0.4, 0.7, 1.0, 2.0]),
        eps=st.sampled_from([0.0, 1e-6, 0.1]),
        min_priority=st.sampled_from([0.5, 1.0, 3.0]),
        seed=st.integers(0, 2**64 - 1),
        data=st.data(),
    )
    def create(self, kind, capacity, obs_shape, act_shape, alpha, eps, min_priority, seed, data):
        event(f"kind: {kind}")
        if kind == "rank":
            self.buf = RankPrioritizedReplayBuffer(capacity, obs_shape, act_shape, alpha=alpha, seed=seed)
            self.model = ReferenceBuffer(capacity, obs_shape, act_shape, alpha=alpha, rank=True)
        else:
            self.buf = PrioritizedReplayBuffer(
                capacity, obs_shape, act_shape, alpha=alpha, eps=eps, min_priority=min_priority, seed=seed
            )
            self.model = ReferenceBuffer(
                capacity, obs_shape, act_shape, alpha=alpha, eps=eps, min_priority=min_priority
            )
        rows = data.draw(st.integers(0, 2 * capacity + 1))
        fields = self.draw_transitions(data, rows=rows)
        assert self.buf.extend(*fields).tolist() == self.model.extend(*fields)


# The profile loaded in tests/conftest.py (max_examples, stateful_step_count) applies.
VariantMachine.TestCase.settings = settings(deadline=None)
# The slow tier (python -m pytest -m slow): long random programs against the reference model.
TestVariantMachine = pytest.mark.slow(VariantMachine.TestCase)
