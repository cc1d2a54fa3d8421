"""The DDPG learner on hand-made batches: TD targets, weighted critic loss, save/load."""

from __future__ import annotations

import pickle
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from pe_ddpg import Agent

OBS_DIM, ACT_DIM = 3, 2


def make_agent(seed: int = 0, **kwargs: object) -> Agent:
    torch.manual_seed(seed)
    return Agent(OBS_DIM, ACT_DIM, hidden_sizes=(16, 12), **kwargs)  # type: ignore[arg-type]


def make_batch(size: int = 6, seed: int = 1, **fields: np.ndarray) -> SimpleNamespace:
    rng = np.random.default_rng(seed)
    batch = {
        "obs": rng.standard_normal((size, OBS_DIM), dtype=np.float32),
        "act": rng.uniform(-1, 1, (size, ACT_DIM)).astype(np.float32),
        "reward": rng.standard_normal(size, dtype=np.float32),
        "next_obs": rng.standard_normal((size, OBS_DIM), dtype=np.float32),
        "terminated": np.zeros(size, np.float32),
        "steps": np.ones(size, np.float32),
        "weights": np.ones(size, np.float32),
    }
    batch.update(fields)
    return SimpleNamespace(**batch)


def target_q(agent: Agent, batch: SimpleNamespace) -> np.ndarray:
    with torch.no_grad():
        next_obs = torch.from_numpy(batch.next_obs)
        return agent.critic_target(next_obs, agent.actor_target(next_obs)).numpy()


def online_q(agent: Agent, batch: SimpleNamespace) -> np.ndarray:
    with torch.no_grad():
        return agent.critic(torch.from_numpy(batch.obs), torch.from_numpy(batch.act)).numpy()


def test_td_error_bootstraps_unless_terminated() -> None:
    agent = make_agent(gamma=0.9)
    batch = make_batch(terminated=np.array([1, 0, 1, 0, 0, 1], np.float32))
    _, td = agent.critic_loss(batch)  # type: ignore[arg-type]
    bootstrap = np.where(batch.terminated == 1.0, 0.0, 0.9 * target_q(agent, batch))
    np.testing.assert_allclose(td.detach().numpy(), batch.reward + bootstrap - online_q(agent, batch), rtol=1e-5,
                               atol=1e-6)
    # A terminated transition's TD error ignores the next state entirely.
    moved = make_batch(terminated=batch.terminated, next_obs=batch.next_obs + 10.0)
    _, td_moved = agent.critic_loss(moved)  # type: ignore[arg-type]
    terminal = batch.terminated == 1.0
    np.testing.assert_allclose(td_moved.detach().numpy()[terminal], td.detach().numpy()[terminal], rtol=1e-6)
    assert not np.allclose(td_moved.detach().numpy()[~terminal], td.detach().numpy()[~terminal])


def test_critic_loss_is_the_importance_weighted_mean_of_squared_td_errors() -> None:
    agent = make_agent()
    weights = np.array([0.1, 1.0, 0.5, 0.0, 0.25, 0.75], np.float32)
    batch = make_batch(weights=weights)
    loss, td = agent.critic_loss(batch)  # type: ignore[arg-type]
    loss.backward()
    gradient = [p.grad.clone() for p in agent.critic.parameters()]  # type: ignore[union-attr]

    # The same gradient, built from each transition's own squared TD error.
    expected = [torch.zeros_like(g) for g in gradient]
    for j in range(len(weights)):
        agent.critic.zero_grad()
        single = make_batch(**{k: v[j:j + 1] for k, v in vars(batch).items()})
        _, td_j = agent.critic_loss(single)  # type: ignore[arg-type]
        (td_j.square().sum() * float(weights[j]) / len(weights)).backward()
        for total, parameter in zip(expected, agent.critic.parameters(), strict=True):
            total += parameter.grad  # type: ignore[operator]
    for got, want in zip(gradient, expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-7)
    assert loss.item() == pytest.approx(float(np.mean(weights * td.detach().numpy() ** 2)), rel=1e-5)
    # Transitions of weight 0 do not move the critic at all.
    zero_weight = make_batch(weights=np.zeros(6, np.float32))
    agent.critic.zero_grad()
    agent.critic_loss(zero_weight)[0].backward()  # type: ignore[arg-type]
    assert all(float(p.grad.abs().sum()) == 0.0 for p in agent.critic.parameters())  # type: ignore[union-attr]


def test_update_reports_td_errors_measured_before_it_and_moves_the_targets_by_tau() -> None:
    agent = make_agent(tau=0.25)
    batch = make_batch()
    _, before = agent.critic_loss(batch)  # type: ignore[arg-type]
    target_before = [p.clone() for p in agent.critic_target.parameters()]
    result = agent.update(batch)  # type: ignore[arg-type]
    np.testing.assert_allclose(result.td_errors, before.detach().numpy(), rtol=1e-6)
    assert result.td_errors.shape == (6,)
    for old, new, online in zip(target_before, agent.critic_target.parameters(), agent.critic.parameters(),
                                strict=True):
        torch.testing.assert_close(new, old + 0.25 * (online - old))


def test_actions_stay_in_the_unit_box() -> None:
    agent = make_agent()
    with torch.no_grad():
        agent.actor.output.bias.fill_(100.0)
    action = agent.act(np.ones(OBS_DIM, np.float32))
    assert action.dtype == np.float32 and action.shape == (ACT_DIM,)
    assert np.all(np.abs(action) <= 1.0)


def test_save_and_load_round_trip(tmp_path: pytest.TempPathFactory) -> None:
    agent = make_agent(gamma=0.95, tau=0.01)
    agent.update(make_batch())  # type: ignore[arg-type]
    agent.save(tmp_path / "agent.pt")  # type: ignore[operator]
    loaded = Agent.load(tmp_path / "agent.pt")  # type: ignore[operator]
    obs = np.linspace(-1, 1, OBS_DIM, dtype=np.float32)
    np.testing.assert_array_equal(loaded.act(obs), agent.act(obs))
    assert loaded.hyperparameters == agent.hyperparameters
    # Optimizer state came back too: the next update is identical.
    batch = make_batch(seed=5)
    np.testing.assert_array_equal(loaded.update(batch).td_errors, agent.update(batch).td_errors)  # type: ignore[arg-type]
    np.testing.assert_array_equal(loaded.act(obs), agent.act(obs))


@pytest.mark.parametrize("twin_critics", [False, True])
def test_the_final_layers_start_small_or_as_the_hidden_ones(twin_critics: bool) -> None:
    small = make_agent(seed=3, twin_critics=twin_critics)
    fan_in = make_agent(seed=3, twin_critics=twin_critics, final_layer_init="fan_in")
    assert fan_in.hyperparameters["final_layer_init"] == "fan_in"
    networks = ["actor", "critic", *(["critic_2"] if twin_critics else [])]
    for name in networks:
        for layer in ("hidden1", "hidden2"):  # the same draws, the same bounds
            torch.testing.assert_close(getattr(getattr(fan_in, name), layer).weight,
                                       getattr(getattr(small, name), layer).weight, rtol=0, atol=0)
        small_output, fan_in_output = getattr(small, name).output, getattr(fan_in, name).output
        bound = 1.0 / np.sqrt(small_output.in_features)  # 1/sqrt(12) for the 16-12 networks here
        for parameter in ("weight", "bias"):
            drawn_small = getattr(small_output, parameter).detach()
            drawn_fan_in = getattr(fan_in_output, parameter).detach()
            assert drawn_small.abs().max() <= 3e-3 < drawn_fan_in.abs().max() <= bound
            # One draw, scaled to each layer's bounds.
            torch.testing.assert_close(drawn_fan_in, drawn_small * (bound / 3e-3), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="final_layer_init must be one of lillicrap, fan_in; got 'zero'"):
        make_agent(final_layer_init="zero")


def test_an_agent_saved_before_final_layer_init_existed_loads_as_lillicrap(tmp_path: Path) -> None:
    agent = make_agent()
    state = agent.state_dict()
    del state["hyperparameters"]["final_layer_init"]
    torch.save(state, tmp_path / "old.pt")
    assert Agent.load(tmp_path / "old.pt").hyperparameters == agent.hyperparameters


class _Payload:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("this must never run",))


def test_loading_never_runs_code_from_the_file(tmp_path: pytest.TempPathFactory,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "evil.pt"  # type: ignore[operator]
    torch.save({"hyperparameters": _Payload()}, path)
    with pytest.raises(ValueError, match="not a readable pe_ddpg agent file"):
        Agent.load(path)
    assert "this must never run" not in capsys.readouterr().out
    path.write_bytes(pickle.dumps({"x": 1})[:5])
    with pytest.raises(ValueError, match="not a readable"):
        Agent.load(path)


def test_loading_networks_of_other_shapes_is_refused(tmp_path: pytest.TempPathFactory) -> None:
    make_agent().save(tmp_path / "a.pt")  # type: ignore[operator]
    other = Agent(OBS_DIM + 1, ACT_DIM, hidden_sizes=(16, 12))
    with pytest.raises(ValueError, match="other shapes"):
        other.load_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))  # type: ignore[operator]


def test_batch_weight_normalization_divides_by_the_minibatch_maximum() -> None:
    weights = np.array([0.01, 0.02, 0.04, 0.01, 0.02, 0.005], np.float32)
    buffer_scaled = make_agent(weight_normalization="buffer")
    batch_scaled = make_agent(weight_normalization="batch")
    batch = make_batch(weights=weights)
    loss, td = buffer_scaled.critic_loss(batch)  # type: ignore[arg-type]
    rescaled, td_again = batch_scaled.critic_loss(batch)  # type: ignore[arg-type]
    torch.testing.assert_close(td, td_again)
    assert rescaled.item() == pytest.approx(loss.item() / 0.04, rel=1e-5)
    with pytest.raises(ValueError, match="weight_normalization"):
        make_agent(weight_normalization="global")


@pytest.mark.parametrize("hidden", [(400, 300), (8, 16)])
def test_the_actors_numpy_forward_is_its_forward(hidden: tuple[int, int]) -> None:
    from pe_ddpg.networks import Actor

    torch.manual_seed(1)
    actor = Actor(5, 2, hidden, "fan_in")  # fan-in final layer: actions away from 0, so tanh's slope matters
    weights = actor.numpy_weights()
    observations = np.random.default_rng(0).normal(0.0, 3.0, (200, 5)).astype(np.float32)
    with torch.inference_mode():
        expected = actor(torch.from_numpy(observations)).numpy()
    actions = np.array([Actor.numpy_forward(weights, obs) for obs in observations])
    assert actions.dtype == np.float32 and actions.shape == (200, 2)
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
    with torch.no_grad():  # copies: changing the module leaves them as they were
        next(actor.parameters()).add_(1.0)
    np.testing.assert_array_equal(Actor.numpy_forward(weights, observations[0]), actions[0])
