"""Agent.update computes what the plain torch update computes, bit for bit.

The package's update calls Adam's fused kernel on lists it keeps, takes one-step discounts without sorting and
skips ``.to(cpu)``: only the Python around the arithmetic changes. tests/reference_update.py is the plain update,
kept with the tests and nowhere in the package; after several updates every parameter, target and optimizer
state of the two agents must be equal.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from pe_ddpg import Agent
from pe_ddpg.agent import discounts
from reference_update import ReferenceUpdate

OBS_DIM, ACT_DIM, UPDATES = 3, 2, 12


def make_agent(**settings: Any) -> Agent:
    torch.manual_seed(0)
    return Agent(OBS_DIM, ACT_DIM, hidden_sizes=(16, 12), **settings)


def batches(n_step: bool) -> list[SimpleNamespace]:
    rng = np.random.default_rng(5)
    made = []
    for _ in range(UPDATES):
        size = 8
        made.append(SimpleNamespace(
            obs=rng.standard_normal((size, OBS_DIM), dtype=np.float32),
            act=rng.uniform(-1, 1, (size, ACT_DIM)).astype(np.float32),
            reward=rng.standard_normal(size, dtype=np.float32),
            next_obs=rng.standard_normal((size, OBS_DIM), dtype=np.float32),
            terminated=(rng.random(size) < 0.2).astype(np.float32),
            steps=(rng.integers(1, 4, size) if n_step else np.ones(size)).astype(np.float32),
            weights=rng.uniform(0.2, 1.0, size).astype(np.float32)))
    return made


def assert_same_state(ours: Agent, reference: Agent) -> None:
    mine, theirs = ours.state_dict(), reference.state_dict()
    assert mine["updates"] == theirs["updates"]
    for name in ("actor", "critic", "actor_target", "critic_target", *(("critic_2",) if ours.critic_2 else ())):
        for key, value in mine[name].items():
            assert torch.equal(value, theirs[name][key]), f"{name}.{key} differs"
    for name in ("actor_optimizer", "critic_optimizer"):
        for index, state in theirs[name]["state"].items():
            for key, value in state.items():
                assert torch.equal(mine[name]["state"][index][key], value), f"{name} state {index}.{key} differs"


SETTINGS = {
    "ddpg": {},
    "ddpg, weight decay and batch normalization": {"critic_weight_decay": 1e-2, "weight_normalization": "batch"},
    "td3": {"twin_critics": True, "policy_delay": 2, "target_noise": 0.2},
    "lap's huber loss": {"critic_loss": "huber"},
    "pal": {"critic_loss": "pal", "twin_critics": True},
}


@pytest.mark.parametrize("n_step", [False, True], ids=["one-step", "n-step"])
@pytest.mark.parametrize("settings", list(SETTINGS.values()), ids=list(SETTINGS))
def test_updates_are_bitwise_those_of_the_plain_torch_update(settings: dict[str, Any], n_step: bool) -> None:
    ours, reference = make_agent(**settings), make_agent(**settings)
    reference_update = ReferenceUpdate(reference)
    for batch in batches(n_step):
        # TD3's target smoothing draws from torch's RNG: both updates draw the same numbers.
        torch.manual_seed(len(batch.obs) + ours.updates)
        result = ours.update(batch)
        torch.manual_seed(len(batch.obs) + reference.updates)
        td_errors, critic_loss, actor_loss = reference_update(batch)
        assert np.array_equal(result.td_errors, td_errors)
        assert (result.critic_loss, result.actor_loss) == (critic_loss, actor_loss)
    assert_same_state(ours, reference)


def test_an_agent_loaded_mid_run_steps_its_loaded_optimizer_state(tmp_path: Path) -> None:
    """After load_state_dict the optimizers hold new state tensors: the update must step those, not the old."""
    run, reference = make_agent(), make_agent()
    reference_update = ReferenceUpdate(reference)
    data = batches(False)
    for batch in data[:5]:
        run.update(batch)
        reference_update(batch)
    run.save(tmp_path / "agent.pt")
    run = make_agent()
    run.update(data[0])  # its kernels' lists now point at this agent's own fresh state
    run.load_state_dict(Agent.load(tmp_path / "agent.pt").state_dict())
    for batch in data[5:]:
        run.update(batch)
        reference_update(batch)
    assert_same_state(run, reference)


@pytest.mark.parametrize("steps", [[1, 1, 1, 1], [1, 3, 1, 2], [2, 2, 2, 2], []])
def test_discounts_are_gamma_to_the_step_count_rounded_once(steps: list[int]) -> None:
    counts = np.array(steps, dtype=np.float32)
    factors = discounts(0.99, counts)
    assert factors.dtype == np.float32 and factors.shape == counts.shape
    assert factors.tolist() == [float(np.float32(0.99 ** k)) for k in steps]
