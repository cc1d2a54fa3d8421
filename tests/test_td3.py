"""TD3 and the loss variants on hand-made batches: the target, the delay, the priority, LAP's and PAL's losses."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from pe_ddpg import Agent, Config, ConfigError, preset, train
from test_agent import ACT_DIM, OBS_DIM, make_batch

TD3 = {"twin_critics": True, "policy_delay": 2, "target_noise": 0.2, "target_noise_clip": 0.5}


def make_td3(seed: int = 0, **kwargs: object) -> Agent:
    torch.manual_seed(seed)
    return Agent(OBS_DIM, ACT_DIM, hidden_sizes=(16, 12), **{**TD3, **kwargs})  # type: ignore[arg-type]


def q(critic: torch.nn.Module, obs: np.ndarray, act: np.ndarray | torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        return critic(torch.from_numpy(obs), torch.as_tensor(act)).numpy()  # type: ignore[no-any-return]


def test_the_target_is_the_smaller_twin_at_a_smoothed_clipped_target_action() -> None:
    agent = make_td3(gamma=0.9, target_noise=5.0, target_noise_clip=0.3)
    batch = make_batch(terminated=np.array([0, 1, 0, 0, 1, 0], np.float32))
    twin = agent.critic_2_target
    assert twin is not None
    with torch.no_grad():  # make the twins disagree both ways, so that the minimum matters
        for parameter in twin.parameters():
            parameter.add_(0.5 * torch.randn_like(parameter))
        mu = agent.actor_target(torch.from_numpy(batch.next_obs))
        gap = q(twin, batch.next_obs, mu) - q(agent.critic_target, batch.next_obs, mu)
        twin.output.bias.sub_(float(np.median(gap)))
    torch.manual_seed(123)
    _, td = agent.critic_loss(batch)  # type: ignore[arg-type]

    torch.manual_seed(123)
    with torch.no_grad():
        mu = agent.actor_target(torch.from_numpy(batch.next_obs))
        noise = (torch.randn_like(mu) * 5.0).clamp(-0.3, 0.3)
        smoothed = (mu + noise).clamp(-1.0, 1.0)
    assert np.all(np.abs((smoothed - mu).numpy()) <= 0.3 + 1e-7) and np.any(np.abs(noise.numpy()) == 0.3)
    lower = np.minimum(q(agent.critic_target, batch.next_obs, smoothed),
                       q(agent.critic_2_target, batch.next_obs, smoothed))  # type: ignore[arg-type]
    assert np.any(lower < q(agent.critic_target, batch.next_obs, smoothed))
    assert np.any(lower < q(agent.critic_2_target, batch.next_obs, smoothed))  # type: ignore[arg-type]
    target = batch.reward + 0.9 * (1.0 - batch.terminated) * lower
    first = target - q(agent.critic, batch.obs, batch.act)
    second = target - q(agent.critic_2, batch.obs, batch.act)  # type: ignore[arg-type]
    # The TD error reported (the new priority) is, per transition, the twin of larger magnitude.
    expected = np.where(np.abs(first) >= np.abs(second), first, second)
    np.testing.assert_allclose(td.detach().numpy(), expected, rtol=1e-5, atol=1e-6)
    assert np.any(expected == first) and np.any(expected == second)


def test_the_actor_and_the_targets_move_every_policy_delay_updates() -> None:
    agent = make_td3(policy_delay=3)
    actor_before = [p.clone() for p in agent.actor.parameters()]
    target_before = [p.clone() for p in agent.critic_2_target.parameters()]  # type: ignore[union-attr]
    critic_before = [p.clone() for p in agent.critic_2.parameters()]  # type: ignore[union-attr]
    results = [agent.update(make_batch(seed=k)) for k in range(3)]  # type: ignore[arg-type]
    assert [r.actor_loss is None for r in results] == [True, True, False]
    assert not all(torch.equal(a, b) for a, b in zip(critic_before, agent.critic_2.parameters(), strict=True))  # type: ignore[union-attr]
    assert not all(torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(target_before, agent.critic_2_target.parameters(),  # type: ignore[union-attr]
                                                     strict=True))
    # After one of two updates only the critics moved.
    lagging = make_td3(policy_delay=2)
    actor_before = [p.clone() for p in lagging.actor.parameters()]
    target_before = [p.clone() for p in lagging.critic_target.parameters()]
    assert lagging.update(make_batch()).actor_loss is None  # type: ignore[arg-type]
    assert all(torch.equal(a, b) for a, b in zip(actor_before, lagging.actor.parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(target_before, lagging.critic_target.parameters(), strict=True))


def test_the_twin_mse_loss_is_the_sum_of_both_weighted_means() -> None:
    agent = make_td3(target_noise=0.0)
    weights = np.array([0.2, 1.0, 0.5, 0.1, 0.25, 0.75], np.float32)
    batch = make_batch(weights=weights)
    loss, _ = agent.critic_loss(batch)  # type: ignore[arg-type]
    target = batch.reward + 0.99 * np.minimum(
        q(agent.critic_target, batch.next_obs, q_act := agent.actor_target(torch.from_numpy(batch.next_obs)).detach()),
        q(agent.critic_2_target, batch.next_obs, q_act))  # type: ignore[arg-type]
    first = target - q(agent.critic, batch.obs, batch.act)
    second = target - q(agent.critic_2, batch.obs, batch.act)  # type: ignore[arg-type]
    assert loss.item() == pytest.approx(float(np.mean(weights * first**2) + np.mean(weights * second**2)), rel=1e-5)


def _deltas(agent: Agent, batch: SimpleNamespace) -> list[np.ndarray]:
    with torch.no_grad():
        next_act = agent.actor_target(torch.from_numpy(batch.next_obs))
    next_q = [q(critic, batch.next_obs, next_act) for critic in (agent.critic_target, agent.critic_2_target) if critic]
    target = batch.reward + 0.99 * np.min(next_q, axis=0)
    return [target - q(critic, batch.obs, batch.act) for critic in (agent.critic, agent.critic_2) if critic]


@pytest.mark.parametrize("twin", [False, True])
def test_lap_is_the_unweighted_huber_loss_with_kappa_1(twin: bool) -> None:
    agent = make_td3(critic_loss="huber", twin_critics=twin, target_noise=0.0)
    batch = make_batch(reward=np.array([-3.0, -0.2, 0.1, 2.5, 0.0, 4.0], np.float32),
                       weights=np.full(6, 0.01, np.float32))
    loss, _ = agent.critic_loss(batch)  # type: ignore[arg-type]

    def huber(x: np.ndarray) -> float:
        return float(np.mean(np.where(np.abs(x) <= 1.0, 0.5 * x**2, np.abs(x) - 0.5)))

    deltas = _deltas(agent, batch)
    assert any(np.any(np.abs(d) > 1.0) for d in deltas) and any(np.any(np.abs(d) < 1.0) for d in deltas)
    assert loss.item() == pytest.approx(sum(huber(d) for d in deltas), rel=1e-5)


@pytest.mark.parametrize("twin", [False, True])
def test_pal_is_their_loss_over_the_mean_clamped_priority(twin: bool) -> None:
    alpha = 0.4
    agent = make_td3(critic_loss="pal", loss_alpha=alpha, twin_critics=twin, target_noise=0.0)
    batch = make_batch(reward=np.array([-3.0, -0.2, 0.1, 2.5, 0.0, 4.0], np.float32))
    loss, _ = agent.critic_loss(batch)  # type: ignore[arg-type]

    def pal(x: np.ndarray) -> float:
        return float(np.mean(np.where(np.abs(x) < 1.0, 0.5 * x**2, np.abs(x) ** (1 + alpha) / (1 + alpha))))

    deltas = _deltas(agent, batch)
    largest = np.max(np.abs(np.stack(deltas)), axis=0)
    expected = sum(pal(d) for d in deltas) / float(np.mean(np.maximum(largest, 1.0) ** alpha))
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    # The normalizer is not differentiated: the gradient is the numerator's, divided by it.
    loss.backward()
    got = [p.grad.clone() for p in agent.critic.parameters()]  # type: ignore[union-attr]
    agent.critic_optimizer.zero_grad()
    critic_q = agent.critic(torch.from_numpy(batch.obs), torch.from_numpy(batch.act))
    with torch.no_grad():
        target = torch.from_numpy(batch.reward + 0.99 * np.min(
            [q(c, batch.next_obs, agent.actor_target(torch.from_numpy(batch.next_obs)))
             for c in (agent.critic_target, agent.critic_2_target) if c], axis=0))
    x = target - critic_q
    numerator = torch.where(x.abs() < 1.0, 0.5 * x.square(), x.abs().pow(1 + alpha) / (1 + alpha)).mean()
    (numerator / float(np.mean(np.maximum(largest, 1.0) ** alpha))).backward()
    for mine, theirs in zip(got, agent.critic.parameters(), strict=True):
        torch.testing.assert_close(mine, theirs.grad, rtol=1e-4, atol=1e-7)
    assert any(float(g.abs().sum()) > 0 for g in got)


def test_a_td3_agent_saves_and_loads_with_its_update_count(tmp_path: Path) -> None:
    agent = make_td3()
    agent.update(make_batch())  # type: ignore[arg-type]
    agent.save(tmp_path / "td3.pt")
    loaded = Agent.load(tmp_path / "td3.pt")
    assert loaded.updates == 1 and loaded.critic_2 is not None
    batch = make_batch(seed=4)
    torch.manual_seed(9)
    mine = agent.update(batch)  # type: ignore[arg-type]
    torch.manual_seed(9)
    theirs = loaded.update(batch)  # type: ignore[arg-type]
    np.testing.assert_array_equal(mine.td_errors, theirs.td_errors)
    assert mine.actor_loss is not None and mine.actor_loss == theirs.actor_loss
    with pytest.raises(ValueError, match="the saved agent has two critics, this one one"):
        Agent(OBS_DIM, ACT_DIM, hidden_sizes=(16, 12)).load_state_dict(torch.load(tmp_path / "td3.pt",
                                                                                  weights_only=True))


def test_the_critic_takes_the_action_at_the_layer_asked(tmp_path: Path) -> None:
    from pe_ddpg.networks import Critic

    obs, act = torch.randn(5, OBS_DIM), torch.rand(5, ACT_DIM) * 2 - 1
    first = Critic(OBS_DIM, ACT_DIM, (16, 12), action_layer=1)
    assert (first.hidden1.in_features, first.hidden2.in_features) == (OBS_DIM + ACT_DIM, 16)
    by_hand = first.output(torch.relu(first.hidden2(torch.relu(first.hidden1(torch.cat((obs, act), -1)))))).squeeze(-1)
    torch.testing.assert_close(first(obs, act), by_hand, rtol=0, atol=0)
    second = Critic(OBS_DIM, ACT_DIM, (16, 12))  # the default: Lillicrap et al.'s
    assert (second.hidden1.in_features, second.hidden2.in_features) == (OBS_DIM, 16 + ACT_DIM)
    by_hand = second.output(torch.relu(second.hidden2(torch.cat((torch.relu(second.hidden1(obs)), act), -1))))
    torch.testing.assert_close(second(obs, act), by_hand.squeeze(-1), rtol=0, atol=0)
    # Through the agent and the config; a checkpoint of the other layout is refused by name.
    agent = make_td3(critic_action_layer=1)
    assert agent.critic.action_layer == agent.critic_2.action_layer == 1  # type: ignore[union-attr]
    agent.save(tmp_path / "first.pt")
    with pytest.raises(ValueError, match="the saved critic takes the action at layer 1, this one at layer 2"):
        make_td3().load_state_dict(torch.load(tmp_path / "first.pt", weights_only=True))
    assert preset("mujoco").critic_action_layer == 1 and Config().critic_action_layer == 2
    with pytest.raises(ConfigError, match="critic_action_layer must be 1 or 2, got 3"):
        Config(critic_action_layer=3)


def test_agent_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="critic_loss must be one of"):
        make_td3(critic_loss="l1")
    with pytest.raises(ValueError, match="policy_delay must be positive, got 0"):
        make_td3(policy_delay=0)
    with pytest.raises(ValueError, match="target_noise must be a finite number >= 0"):
        make_td3(target_noise=-0.1)


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(handle)]


FAST = {"episodes": 4, "max_episode_steps": 50, "hidden_sizes": (16, 16), "checkpoint_every": 2,
        "learning_starts": 10, "random_steps": 20}


@pytest.mark.parametrize(("algo", "prioritization"), [
    ("td3", "proportional"), ("pe-td3", "rank"),
    *(pytest.param(*case, marks=pytest.mark.slow) for case in
      [("pe-td3", "proportional"), ("pe-td3", "pal"), ("pe-ddpg", "pal"), ("pe-ddpg", "rank"), ("pe-td3", "lap")]),
])
def test_td3_and_pal_runs_are_reproducible_and_resume_exactly(tmp_path: Path, algo: str, prioritization: str) -> None:
    config = preset("default", algo=algo, prioritization=prioritization, **FAST)
    straight = train(config, out=tmp_path / "straight", progress=False)
    train(config, out=tmp_path / "resumed", progress=False, stop_after=2)
    train(config, out=tmp_path / "resumed", progress=False, resume=True)
    assert _rows(tmp_path / "straight") == _rows(tmp_path / "resumed")
    assert all(np.isfinite(straight.returns))
    # The actor learns every second update: its mean loss is over half the updates, never nan.
    assert all(row["actor_loss"] != "nan" for row in _rows(tmp_path / "straight")[1:])


def test_the_config_names_each_learner_and_loss() -> None:
    assert not Config(algo="td3").prioritized and Config(algo="td3").twin_delayed
    assert Config(algo="pe-td3").prioritized and Config(algo="pe-td3").critic_loss == "mse"
    pal = Config(algo="pe-td3", prioritization="pal")
    assert not pal.prioritized and pal.critic_loss == "pal"
    assert Config(algo="ddpg", prioritization="pal").critic_loss == "mse"
    lap = Config(algo="pe-td3", prioritization="lap")
    assert lap.prioritized and lap.critic_loss == "huber"
    assert Config(algo="pe-ddpg", prioritization="rank").critic_loss == "mse"
    # DDPG does not read TD3's settings; TD3 does.
    assert Config(algo="ddpg").computes_the_same_as(Config(algo="ddpg", policy_delay=5, target_noise=0.0))
    assert not Config(algo="td3").computes_the_same_as(Config(algo="td3", policy_delay=5))
    with pytest.raises(ConfigError, match="prioritization must be one of"):
        Config(prioritization="lifo")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="policy_delay must be positive"):
        Config(policy_delay=0)


def test_the_mujoco_preset_trains_td3_on_hopper(tmp_path: Path) -> None:
    config = preset("mujoco", algo="pe-td3", env_id="Hopper-v5", episodes=3, max_episode_steps=40,
                    random_steps=30, learning_starts=30, hidden_sizes=(16, 16))
    result = train(config, out=tmp_path / "hopper", progress=False)
    assert len(result.returns) == 3 and result.agent.critic_2 is not None and result.agent.updates > 0


def test_a_mujoco_task_without_mujoco_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import gymnasium as gym
    from pe_ddpg import make_env

    def missing(*args: object, **kwargs: object) -> None:
        raise gym.error.DependencyNotInstalled('MuJoCo is not installed, run `pip install "gymnasium[mujoco]"`')

    monkeypatch.setattr(gym, "make", missing)
    with pytest.raises(ConfigError, match=r"^Hopper-v5 needs MuJoCo: pip install 'pe-ddpg\[mujoco\]'$"):
        make_env(Config(env_id="Hopper-v5"))


@pytest.mark.parametrize(("settings", "kind", "min_priority"), [
    ({"algo": "ddpg"}, "ReplayBuffer", None), ({"algo": "pe-td3", "prioritization": "pal"}, "ReplayBuffer", None),
    ({"algo": "pe-ddpg"}, "PrioritizedReplayBuffer", 0.0),
    ({"algo": "pe-td3", "prioritization": "lap", "alpha": 0.4}, "PrioritizedReplayBuffer", 1.0),
    ({"algo": "pe-td3", "prioritization": "rank", "alpha": 0.7}, "RankPrioritizedReplayBuffer", None),
])
def test_the_buffer_decides_the_prioritization(settings: dict[str, object], kind: str,
                                               min_priority: float | None) -> None:
    from pe_ddpg import make_buffer

    buffer = make_buffer(Config(buffer_size=1000, **settings), 3, 1, seed=0)  # type: ignore[arg-type]
    assert type(buffer).__name__ == kind
    if min_priority is not None:
        assert buffer.min_priority == min_priority  # type: ignore[union-attr]
    if kind != "ReplayBuffer":
        assert buffer.alpha == settings.get("alpha", 0.6)  # type: ignore[union-attr]
