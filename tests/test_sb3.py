"""pe_ddpg.sb3: prioritized replay inside Stable-Baselines3's DDPG, TD3 and SAC.

The buffer keeps SB3's semantics (a step of every env at once, truncation not
terminal, VecNormalize at sampling); the algorithms are SB3's own but for the
weighted critic loss and the priorities, which the exact-equality test against
SB3's own gradient step proves. Small networks and a few hundred steps: the
file runs in well under a minute.
"""

from __future__ import annotations

import importlib
import json
import math
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from pe_ddpg.sb3 import PERDDPG, PERSAC, PERTD3, PrioritizedReplayBuffer, PrioritizedReplayBufferSamples
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

ROOT = Path(__file__).resolve().parents[1]
PER_CLASSES = [PERDDPG, PERTD3, PERSAC]
SB3_OF = {PERDDPG: DDPG, PERTD3: TD3, PERSAC: SAC}
OBS = spaces.Box(-10.0, 10.0, (3,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)
NET = [32, 32]


def make_model(cls: type, env: Any = "Pendulum-v1", seed: int = 0, **kwargs: Any) -> Any:
    # A fresh policy_kwargs each time: SB3 writes into it.
    settings = {"learning_starts": 100, "batch_size": 64, "seed": seed, "device": "cpu",
                "policy_kwargs": {"net_arch": NET}, **kwargs}
    return cls("MlpPolicy", env, **settings)


def state_of(model: Any) -> dict[str, th.Tensor]:
    """Every tensor that training changes: networks, targets, optimizers (and SAC's entropy coefficient)."""
    state = {f"policy.{k}": v.clone() for k, v in model.policy.state_dict().items()}
    for name in ("actor", "critic"):
        for i, group in enumerate(getattr(model, name).optimizer.state_dict()["state"].values()):
            state.update({f"{name}.optimizer.{i}.{k}": v.clone() for k, v in group.items()})
    if getattr(model, "log_ent_coef", None) is not None:
        state["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return state


def assert_same_state(a: Any, b: Any) -> None:
    sa, sb = state_of(a), state_of(b)
    assert sa.keys() == sb.keys()
    different = [k for k in sa if not th.equal(sa[k], sb[k])]
    assert not different, f"differ: {different[:5]}"


def fill(buffer: PrioritizedReplayBuffer, steps: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    n = buffer.n_envs
    for _ in range(steps):
        buffer.add(rng.standard_normal((n, 3), dtype=np.float32), rng.standard_normal((n, 3), dtype=np.float32),
                   rng.uniform(-1, 1, (n, 2)).astype(np.float32), rng.standard_normal(n).astype(np.float32),
                   np.zeros(n, bool), [{} for _ in range(n)])


def tensors(samples: PrioritizedReplayBufferSamples) -> list[th.Tensor]:
    return [*samples[:5], samples.weights, samples.indices, samples.generations]


def read_all(buffer: PrioritizedReplayBuffer) -> PrioritizedReplayBufferSamples:
    """Every stored transition once, in slot order (stratified sampling over equal priorities, beta 0)."""
    size = len(buffer.engine)
    assert np.all(buffer.engine.priorities() == buffer.engine.priorities()[0]), "needs equal priorities"
    samples = buffer.sample(size, beta=0.0)
    order = th.argsort(samples.indices)
    assert th.equal(samples.indices[order], th.arange(size))
    fields = [None if field is None else field[order] for field in samples[:6]]
    out = PrioritizedReplayBufferSamples(*fields)
    out.weights, out.indices, out.generations = samples.weights[order], samples.indices[order], \
        samples.generations[order]
    return out


# --- the missing extra --------------------------------------------------------------------------------------------

def test_without_stable_baselines3_the_import_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # as if it were not installed
    monkeypatch.delitem(sys.modules, "pe_ddpg.sb3")
    with pytest.raises(ImportError) as raised:
        importlib.import_module("pe_ddpg.sb3")
    assert str(raised.value) == "pe_ddpg.sb3 needs Stable-Baselines3: pip install 'pe-ddpg[sb3]'"
    assert raised.value.__cause__ is None and raised.value.__suppress_context__


def _import_beside_sb3(version: str, monkeypatch: pytest.MonkeyPatch) -> Any:
    """Import pe_ddpg.sb3 anew with SB3 claiming ``version``; this test's module and classes are given back after."""
    import pe_ddpg
    import stable_baselines3

    monkeypatch.setattr(stable_baselines3, "__version__", version)
    monkeypatch.setattr(pe_ddpg, "sb3", sys.modules["pe_ddpg.sb3"])
    monkeypatch.delitem(sys.modules, "pe_ddpg.sb3")
    return importlib.import_module("pe_ddpg.sb3")


@pytest.mark.parametrize("version", ["2.9.0", "2.9.2", "2.9", "2.9.3.dev1", "2.9.2+local"])
def test_the_sb3_versions_whose_train_ours_follow_are_accepted(version: str, monkeypatch: pytest.MonkeyPatch) -> None:
    module = _import_beside_sb3(version, monkeypatch)
    assert module.PERTD3 is not PERTD3 and issubclass(module.PERTD3, TD3)  # a module made anew, whole


@pytest.mark.parametrize("version", ["2.8.0", "2.10.0", "2.10.0a0", "2.90.0", "3.0.0", "12.9.0", "unknown"])
def test_another_sb3_version_is_refused_at_import(version: str, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ImportError) as raised:
        _import_beside_sb3(version, monkeypatch)
    assert str(raised.value) == (
        "pe_ddpg.sb3 follows Stable-Baselines3 >=2.9,<2.10 (PERTD3 and PERSAC train with edited copies of its TD3 "
        f"and SAC train()), and Stable-Baselines3 {version} is installed: pip install 'stable-baselines3>=2.9,<2.10'")


# --- the buffer on its own ----------------------------------------------------------------------------------------

def test_add_stores_each_env_in_its_own_slot_and_sample_returns_sb3_fields() -> None:
    buffer = PrioritizedReplayBuffer(7, OBS, ACT, n_envs=3, seed=0)  # 7 // 3 = 2 steps of 3, as in SB3
    assert buffer.buffer_size == 2 and len(buffer.engine) == 0 and buffer.engine.capacity == 6
    for step in range(2):
        code = 10.0 * step + np.arange(3, dtype=np.float32)  # 10 * step + env
        column = code[:, None]
        buffer.add(np.repeat(column, 3, 1), np.repeat(-column, 3, 1), np.repeat(column / 100, 2, 1), code + 0.5,
                   np.zeros(3, bool), [{}, {}, {}])
    assert buffer.full and buffer.pos == 0 and buffer.size() == 2
    samples = read_all(buffer)
    assert isinstance(samples, ReplayBufferSamples) and samples.discounts is None
    code = th.tensor([0.0, 1, 2, 10, 11, 12])  # slot = step * n_envs + env
    assert th.equal(samples.observations, code[:, None].repeat(1, 3))
    assert th.equal(samples.next_observations, -code[:, None].repeat(1, 3))
    assert th.equal(samples.actions, (code[:, None] / 100).repeat(1, 2))
    assert th.equal(samples.rewards, (code + 0.5)[:, None]) and th.equal(samples.dones, th.zeros(6, 1))
    assert th.equal(samples.weights, th.ones(6, 1)) and th.equal(samples.generations, th.ones(6, dtype=th.int64))
    for field in tensors(samples)[:6]:
        assert field.dtype == th.float32 and field.device == th.device("cpu")
    assert samples.indices.dtype == th.int64 and samples.generations.dtype == th.int64


@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_a_truncation_is_stored_as_not_terminal(handle_timeout_termination: bool) -> None:
    buffer = PrioritizedReplayBuffer(3, OBS, ACT, n_envs=3, handle_timeout_termination=handle_timeout_termination)
    buffer.add(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3), np.array([True, True, False]),
               [{"TimeLimit.truncated": True}, {"TimeLimit.truncated": False}, {}])
    expected = [0.0, 1.0, 0.0] if handle_timeout_termination else [1.0, 1.0, 0.0]
    assert read_all(buffer).dones.flatten().tolist() == expected


def test_sample_normalizes_through_vecnormalize() -> None:
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0), gamma=0.99)
    env.reset()
    for _ in range(50):
        env.step(np.array([env.action_space.sample()]))  # moves the running statistics
    buffer = PrioritizedReplayBuffer(20, env.observation_space, env.action_space, seed=0)
    fill_obs = np.random.default_rng(1).standard_normal((20, 1, 3)).astype(np.float32)
    for i in range(20):
        buffer.add(fill_obs[i], fill_obs[i] + 1, np.zeros((1, 1)), np.full(1, -3.0), np.zeros(1), [{}])
    buffer.seed(5)
    raw = buffer.sample(8)
    buffer.seed(5)
    normalized = buffer.sample(8, env=env)
    assert th.equal(raw.indices, normalized.indices)
    expected_obs = env.normalize_obs(raw.observations.numpy())
    np.testing.assert_allclose(normalized.observations.numpy(), expected_obs, rtol=1e-6)
    np.testing.assert_allclose(normalized.next_observations.numpy(), env.normalize_obs(raw.next_observations.numpy()),
                               rtol=1e-6)
    np.testing.assert_allclose(normalized.rewards.numpy(), env.normalize_reward(raw.rewards.numpy()), rtol=1e-6)
    assert not np.allclose(normalized.observations.numpy(), raw.observations.numpy())


def test_priorities_come_from_absolute_td_errors_and_stale_slots_are_skipped() -> None:
    buffer = PrioritizedReplayBuffer(4, OBS, ACT, alpha=0.5, eps=0.01, seed=0)
    fill(buffer, 4)
    samples = buffer.sample(4, beta=0.4)
    fill(buffer, 1)  # overwrites slot 0
    fresh = buffer.engine.priorities(np.array([0]))
    td = th.tensor([[-3.0], [1.0], [0.25], [-0.5]])
    buffer.update_priorities(samples.indices, td, samples.generations)
    expected = (td.abs().flatten().numpy().astype(np.float64) + 0.01) ** 0.5
    stale = (samples.indices == 0).numpy()
    got = buffer.engine.priorities(samples.indices.numpy())
    np.testing.assert_allclose(got[~stale], expected[~stale], rtol=1e-12)
    assert np.all(got[stale] == fresh[0]) and buffer.engine.priorities(np.array([0])) == fresh


def test_pickle_and_reseeding_continue_identically() -> None:
    buffer = PrioritizedReplayBuffer(50, OBS, ACT, n_envs=2, seed=3)
    fill(buffer, 20)
    first = buffer.sample(16, beta=0.5)
    buffer.update_priorities(first.indices, th.linspace(0, 4, 16), first.generations)
    copy = pickle.loads(pickle.dumps(buffer))
    assert copy.pos == buffer.pos and copy.size() == buffer.size() and copy.alpha == 0.6
    for a, b in zip(tensors(buffer.sample(16, beta=0.7)), tensors(copy.sample(16, beta=0.7)), strict=True):
        assert th.equal(a, b)
    buffer.seed(11)
    copy.seed(11)
    a, b = buffer.sample(16), copy.sample(16)
    assert th.equal(a.indices, b.indices) and th.equal(a.weights, b.weights)
    np.testing.assert_array_equal(buffer.engine.priorities(), copy.engine.priorities())


def test_n_step_returns_are_summed_per_env_and_cut_at_each_kind_of_end() -> None:
    buffer = PrioritizedReplayBuffer(20, OBS, ACT, n_envs=2, n_steps=3, gamma=0.5, seed=0)
    rewards = [[1.0, 10.0], [2.0, 20.0], [4.0, 40.0], [8.0, 80.0], [16.0, 160.0]]
    # env 0 terminates at its third step, env 1 is truncated by a time limit at its second
    ends = [[False, False], [False, True], [True, False], [False, False], [False, False]]
    infos = [[{}, {}], [{}, {"TimeLimit.truncated": True}], [{}, {}], [{}, {}], [{}, {}]]
    stored_after = []
    for step in range(5):
        obs = np.array([[step, 0, 0], [step, 1, 0]], np.float32)  # (step, env, 0)
        buffer.add(obs, obs + np.array([0, 0, 0.5], np.float32), np.zeros((2, 2), np.float32),
                   np.array(rewards[step], np.float32), np.array(ends[step]), infos[step])
        stored_after.append(len(buffer.engine))
    assert stored_after == [0, 2, 5, 5, 6] and buffer.pos == 5
    samples = read_all(buffer)
    # (first step, env), summed reward, the next observation's (step, env), terminal, steps summed
    expected = [((0, 1), 10 + 0.5 * 20, (1, 1), 0.0, 2), ((1, 1), 20.0, (1, 1), 0.0, 1),
                ((0, 0), 1 + 0.5 * 2 + 0.25 * 4, (2, 0), 1.0, 3), ((1, 0), 2 + 0.5 * 4, (2, 0), 1.0, 2),
                ((2, 0), 4.0, (2, 0), 1.0, 1), ((2, 1), 40 + 0.5 * 80 + 0.25 * 160, (4, 1), 0.0, 3)]
    assert samples.observations[:, :2].tolist() == [list(first) for first, *_ in expected]
    assert samples.rewards.flatten().tolist() == [reward for _, reward, *_ in expected]
    assert samples.next_observations.tolist() == [[*after, 0.5] for _, _, after, *_ in expected]
    assert samples.dones.flatten().tolist() == [done for *_, done, _ in expected]
    assert samples.discounts.flatten().tolist() == [0.5 ** k for *_, k in expected]
    # Pending steps travel with a pickled buffer: both copies complete the same transition next.
    copy = pickle.loads(pickle.dumps(buffer))
    for each in (buffer, copy):
        each.add(np.full((2, 3), 9, np.float32), np.full((2, 3), 9.5, np.float32), np.zeros((2, 2), np.float32),
                 np.array([32.0, 320.0], np.float32), np.zeros(2, bool), [{}, {}])
    assert len(buffer.engine) == len(copy.engine) == 8  # (3, 0) and (3, 1) complete
    assert th.equal(read_all(buffer).rewards, read_all(copy).rewards)
    assert read_all(buffer).rewards[-2:].flatten().tolist() == [8 + 0.5 * 16 + 0.25 * 32, 80 + 0.5 * 160 + 0.25 * 320]


def test_add_refuses_infos_of_another_number_of_environments() -> None:
    buffer = PrioritizedReplayBuffer(10, OBS, ACT, n_envs=2, seed=0)
    row = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match=r"^add: 1 infos for 2 environments$"):
        buffer.add(row, row, np.zeros((2, 2), np.float32), np.zeros(2, np.float32), np.ones(2, bool),
                   [{"TimeLimit.truncated": True}])
    assert len(buffer.engine) == 0 and buffer.pos == 0


def test_steps_waiting_for_their_rewards_hold_the_old_gamma_too() -> None:
    buffer = PrioritizedReplayBuffer(10, OBS, ACT, n_steps=3, gamma=0.9, seed=0)
    fill(buffer, 2)  # two steps wait, none stored: cut, they would sum two rewards with 0.9
    with pytest.raises(ValueError, match=r"discounted with gamma=0\.9; the model has gamma=0\.5 "):
        buffer.continue_with(n_steps=1, gamma=0.5, alpha=buffer.alpha, eps=buffer.eps, source="buffer.pkl")
    assert len(buffer.engine) == 0 and (buffer.n_steps, buffer.gamma) == (3, 0.9)


def test_a_buffer_pickled_before_n_step_returns_loads_as_one_step() -> None:
    buffer = PrioritizedReplayBuffer(10, OBS, ACT, seed=0)
    fill(buffer, 3)
    for name in ("n_steps", "gamma", "_returns", "_last_next_obs"):  # what an earlier version's pickle lacks
        delattr(buffer, name)
    old = pickle.loads(pickle.dumps(buffer))
    fill(old, 1)
    assert len(old.engine) == 4 and old.n_steps == 1 and old.sample(4).discounts is None


@pytest.mark.parametrize(("observation_space", "action_space", "options", "message"), [
    (spaces.Dict({"x": OBS}), ACT, {}, "PrioritizedReplayBuffer needs a Box observation_space, got Dict("),
    (OBS, ACT, {"n_steps": 0}, "n_steps must be an integer from 1 to 65536, got 0"),
    (OBS, spaces.Discrete(3), {}, "PrioritizedReplayBuffer needs a Box action_space, got Discrete(3)"),
    (OBS, ACT, {"optimize_memory_usage": True},
     "PrioritizedReplayBuffer does not support optimize_memory_usage=True"),
])
def test_the_buffer_refuses_what_it_does_not_support(observation_space: Any, action_space: Any,
                                                      options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=r"^[^\n]*$") as raised:
        PrioritizedReplayBuffer(10, observation_space, action_space, **options)
    assert str(raised.value).startswith(message)


class DictObservationEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    observation_space = spaces.Dict({"x": OBS})
    action_space = ACT

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        return {"x": np.zeros(3, np.float32)}, {}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        return {"x": np.zeros(3, np.float32)}, 0.0, False, False, {}


@pytest.mark.parametrize(("policy", "env", "options", "message"), [
    ("MultiInputPolicy", DictObservationEnv(), {}, "PrioritizedReplayBuffer needs a Box observation_space, got Dict("),
    ("MlpPolicy", "Pendulum-v1", {"optimize_memory_usage": True},
     "PrioritizedReplayBuffer does not support optimize_memory_usage=True"),
    ("MlpPolicy", "Pendulum-v1", {"n_steps": 3, "replay_buffer_kwargs": {"n_steps": 2}},
     "replay_buffer_kwargs has n_steps=2 but PERTD3 has n_steps=3: pass n_steps= to PERTD3 only"),
    ("MlpPolicy", "Pendulum-v1", {"replay_buffer_class": ReplayBuffer},
     "PERTD3 needs replay_buffer_class=pe_ddpg.sb3.PrioritizedReplayBuffer (or a subclass), got ReplayBuffer"),
    ("MlpPolicy", "Pendulum-v1", {"replay_buffer_kwargs": {"alpha": 0.9}},
     "replay_buffer_kwargs has alpha=0.9 but PERTD3 has alpha=0.6: pass alpha= to PERTD3 only"),
    ("MlpPolicy", "Pendulum-v1", {"beta_start": 1.5}, "beta_start must be in [0, 1], got 1.5"),
])
def test_the_algorithms_refuse_at_construction(policy: str, env: Any, options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=r"^[^\n]*$") as raised:
        PERTD3(policy, env, **options)
    assert str(raised.value).startswith(message)


# --- the algorithms -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("cls", [PERDDPG, pytest.param(PERTD3, marks=pytest.mark.slow),
                                 pytest.param(PERSAC, marks=pytest.mark.slow)])
def test_the_same_seed_gives_identical_parameters(cls: type) -> None:
    runs = [make_model(cls, seed=seed).learn(200) for seed in (4, 4, *([5] if cls is PERTD3 else []))]
    assert_same_state(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0].replay_buffer.engine.priorities(), runs[1].replay_buffer.engine.priorities())
    if len(runs) == 3:  # another seed, other parameters: the comparison can fail
        other = state_of(runs[2])
        assert not any(th.equal(v, other[k]) for k, v in state_of(runs[0]).items() if k.startswith("policy.actor."))


@pytest.mark.parametrize("cls", [PERTD3, PERSAC])
def test_n_step_training_waits_for_the_first_stored_transition(cls: type) -> None:
    model = make_model(cls, env=make_vec_env("Pendulum-v1", n_envs=4), n_steps=3, learning_starts=0)
    model.learn(8)  # two steps of 4 envs: SB3 calls train() after the first, when no 3-step sum is complete
    assert len(model.replay_buffer.engine) == 0 and model._n_updates == 0
    model.learn(16, reset_num_timesteps=False)
    assert len(model.replay_buffer.engine) > 0 and model._n_updates > 0


def test_a_reset_by_learn_stores_the_waiting_steps_cut_short() -> None:
    model = make_model(PERTD3, n_steps=3, learning_starts=10**6).learn(50)  # Pendulum: no episode ends in 50 steps
    assert len(model.replay_buffer.engine) == 48  # two steps wait for their third reward
    where = model._last_obs.copy()  # the observation the episode stands at
    model.learn(50)  # reset_num_timesteps=True: SB3 resets the env, so the episode ends here
    rows = read_all(model.replay_buffer)
    assert len(rows.rewards) == 98
    assert th.equal(rows.next_observations[48:50], th.from_numpy(np.repeat(where, 2, axis=0)))
    assert rows.dones[48:50].flatten().tolist() == [0.0, 0.0]
    steps = np.array([3, 3, 2, 1, 3], np.float32)  # rows 46-50: whole sums, the two cut ones, the next episode's
    assert th.equal(rows.discounts[46:51].flatten(), th.from_numpy(0.99**steps))


def test_load_with_another_gamma_and_n_steps_builds_the_buffer_with_them(tmp_path: Path) -> None:
    make_model(PERTD3, learning_starts=10**6).learn(10).save(tmp_path / "model.zip")
    loaded = PERTD3.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=1), device="cpu",
                         gamma=0.95, n_steps=3)
    assert (loaded.replay_buffer.gamma, loaded.replay_buffer.n_steps) == (0.95, 3)
    assert "gamma" not in loaded.replay_buffer_kwargs and "n_steps" not in loaded.replay_buffer_kwargs


@pytest.mark.parametrize("cls", [PERTD3, pytest.param(PERSAC, marks=pytest.mark.slow)])
def test_save_and_load_of_model_and_buffer_continue_identically(cls: type, tmp_path: Path) -> None:
    model = make_model(cls, seed=1, learning_starts=50).learn(150)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = cls.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=1), device="cpu")
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert type(loaded.replay_buffer) is PrioritizedReplayBuffer
    assert (loaded.alpha, loaded.beta_start, loaded.eps) == (model.alpha, model.beta_start, model.eps)
    np.testing.assert_array_equal(loaded.replay_buffer.engine.priorities(), model.replay_buffer.engine.priorities())
    assert_same_state(model, loaded)

    # Both continue from a fresh env with the same seeds: only what was saved can make them differ.
    model.set_env(make_vec_env("Pendulum-v1", n_envs=1))
    for m in (model, loaded):
        m.set_random_seed(7)
        m.learn(100, reset_num_timesteps=False)
    assert model.num_timesteps == loaded.num_timesteps == 250
    assert_same_state(model, loaded)
    np.testing.assert_array_equal(loaded.replay_buffer.engine.priorities(), model.replay_buffer.engine.priorities())


def test_a_loaded_buffer_stores_with_the_models_n_steps_and_gamma(tmp_path: Path) -> None:
    earlier = make_model(PERTD3, learning_starts=10**6).learn(20)
    for name in ("n_steps", "gamma", "_returns", "_last_next_obs"):  # as an earlier version pickled it
        delattr(earlier.replay_buffer, name)
    earlier.save_replay_buffer(tmp_path / "one-step.pkl")
    model = make_model(PERTD3, learning_starts=10**6, n_steps=3, gamma=0.95)
    model.load_replay_buffer(tmp_path / "one-step.pkl")
    assert (model.replay_buffer.n_steps, model.replay_buffer.gamma) == (3, 0.95)
    model.learn(10, reset_num_timesteps=False)  # 8 sums of 3 rewards complete, 2 steps wait
    rows = read_all(model.replay_buffer)
    assert th.equal(rows.discounts.flatten(), th.from_numpy(0.95 ** np.array([1] * 20 + [3] * 8, np.float32)))

    # Back into a one-step model: the 2 waiting steps are stored cut short, and the longer sums keep their discount.
    model.save_replay_buffer(tmp_path / "three-step.pkl")
    one_step = make_model(PERTD3, learning_starts=10**6, gamma=0.95)
    one_step.load_replay_buffer(tmp_path / "three-step.pkl")
    rows = read_all(one_step.replay_buffer)
    assert one_step.replay_buffer.n_steps == 1 and len(rows.rewards) == 30
    assert th.equal(rows.discounts.flatten()[20:], th.from_numpy(0.95 ** np.array([3] * 8 + [2, 1], np.float32)))
    # Its sums were discounted with 0.95, one-step model or not: another gamma is refused.
    one_step.save_replay_buffer(tmp_path / "sums.pkl")
    with pytest.raises(ValueError, match=r"holds sums of several rewards discounted with gamma=0\.95; the model has "
                                         r"gamma=0\.9 "):
        make_model(PERTD3, learning_starts=10**6, gamma=0.9).load_replay_buffer(tmp_path / "sums.pkl")


@pytest.mark.parametrize(("settings", "message"), [
    ({"n_steps": 3, "gamma": 0.9},
     r"holds sums of several rewards discounted with gamma=0\.99; the model has gamma=0\.9 "),
    ({"n_steps": 3, "alpha": 0.5}, r"holds priorities made with alpha=0\.6; the model has alpha=0\.5$"),
    ({"n_steps": 3, "eps": 0.01}, r"holds priorities made with eps=1e-06; the model has eps=0\.01$"),
])
def test_a_buffer_that_cannot_serve_the_model_is_refused(settings: dict[str, Any], message: str,
                                                         tmp_path: Path) -> None:
    make_model(PERTD3, learning_starts=10**6, n_steps=3).learn(10).save_replay_buffer(tmp_path / "buffer.pkl")
    model = make_model(PERTD3, learning_starts=10**6, **settings)
    buffer = model.replay_buffer
    with pytest.raises(ValueError, match=message):
        model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer is buffer


def test_loading_a_uniform_buffer_is_refused(tmp_path: Path) -> None:
    model = make_model(PERTD3)
    save_to_pkl(tmp_path / "uniform.pkl", ReplayBuffer(10, OBS, ACT))
    message = r"^PERTD3 needs a pe_ddpg\.sb3\.PrioritizedReplayBuffer; .*uniform\.pkl holds a ReplayBuffer$"
    buffer = model.replay_buffer
    with pytest.raises(TypeError, match=message):
        model.load_replay_buffer(tmp_path / "uniform.pkl")
    assert model.replay_buffer is buffer


def pendulum_dynamics(samples: ReplayBufferSamples) -> tuple[np.ndarray, np.ndarray]:
    """Pendulum-v1's next observation and reward from each stored (obs, action): g 10, m 1, l 1, dt 0.05."""
    obs, action = samples.observations.numpy().astype(np.float64), samples.actions.numpy().astype(np.float64)
    theta, speed = np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2]
    torque = np.clip(2.0 * action[:, 0], -2.0, 2.0)  # SB3 stores the action rescaled to [-1, 1]
    normalized = (theta + np.pi) % (2 * np.pi) - np.pi
    reward = -(normalized**2 + 0.1 * speed**2 + 0.001 * torque**2)
    new_speed = np.clip(speed + (3 * 10.0 / 2 * np.sin(theta) + 3.0 * torque) * 0.05, -8, 8)
    new_theta = theta + new_speed * 0.05
    return np.stack([np.cos(new_theta), np.sin(new_theta), new_speed], 1), reward


@pytest.mark.parametrize(("n_envs", "vec_env_cls"), [(1, DummyVecEnv), (4, DummyVecEnv),
                                                        pytest.param(2, SubprocVecEnv, marks=pytest.mark.slow)])
def test_vectorized_envs_store_true_transitions_and_train(n_envs: int, vec_env_cls: type) -> None:
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls)
    try:
        model = make_model(PERTD3, env=env, learning_starts=100).learn(300)
    finally:
        env.close()
    buffer = model.replay_buffer
    assert model.num_timesteps == 300 and len(buffer.engine) == 300 and buffer.size() == 300 // n_envs
    samples = buffer.sample(256, beta=1.0)
    next_obs, reward = pendulum_dynamics(samples)
    np.testing.assert_allclose(samples.next_observations.numpy(), next_obs, atol=2e-5)
    np.testing.assert_allclose(samples.rewards.numpy()[:, 0], reward, rtol=1e-4, atol=1e-4)
    priorities = buffer.engine.priorities()
    assert np.unique(priorities).size > 100  # written back from TD errors, not left at the initial max


@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_pendulum_time_limits_are_stored_as_not_terminal(handle_timeout_termination: bool) -> None:
    model = make_model(PERTD3, learning_starts=10**6,  # collect only, so that every priority stays equal
                       replay_buffer_kwargs={"handle_timeout_termination": handle_timeout_termination}).learn(400)
    dones = read_all(model.replay_buffer).dones.flatten()
    ends = [199, 399] if not handle_timeout_termination else []  # Pendulum-v1 truncates after 200 steps
    assert th.nonzero(dones).flatten().tolist() == ends


@pytest.mark.slow
def test_beta_rises_linearly_from_beta_start_to_one_over_learn() -> None:
    model = make_model(PERTD3, beta_start=0.2, learning_starts=100)
    seen: list[tuple[int, float]] = []
    sample = model.replay_buffer.sample

    def spy(batch_size: int, env: Any = None, beta: float = 0.4) -> PrioritizedReplayBufferSamples:
        seen.append((model.num_timesteps, beta))
        return sample(batch_size, env, beta)

    model.replay_buffer.sample = spy
    model.learn(300)
    assert len(seen) == 200
    for steps, beta in seen:
        assert beta == pytest.approx(0.2 + 0.8 * steps / 300, abs=1e-12)
    assert seen[0][1] == pytest.approx(0.2 + 0.8 * 101 / 300) and seen[-1][1] == 1.0
    assert model.logger.name_to_value["train/beta"] == 1.0


def fixed_batch(model: Any, size: int = 64, beta: float = 1.0) -> PrioritizedReplayBufferSamples:
    """A batch from the model's own buffer, after random priorities (so weights differ at beta > 0)."""
    buffer = model.replay_buffer
    everything = buffer.sample(len(buffer.engine), beta=0.0)
    buffer.update_priorities(everything.indices, th.rand(len(everything.indices)) * 5, everything.generations)
    return buffer.sample(size, beta=beta)


def hand_target(model: Any, batch: PrioritizedReplayBufferSamples, seed: int) -> th.Tensor:
    """y_j of the algorithm, from the equations, drawing its random numbers in train()'s order after seed."""
    th.manual_seed(seed)
    with th.no_grad():
        if isinstance(model, SAC):
            model.actor.action_log_prob(batch.observations)  # train() draws the policy's actions first
            alpha = th.exp(model.log_ent_coef)
            next_action, next_log_prob = model.actor.action_log_prob(batch.next_observations)
            q_next = th.cat(model.critic_target(batch.next_observations, next_action), 1)
            next_value = th.min(q_next, 1, keepdim=True)[0] - alpha * next_log_prob.reshape(-1, 1)
        else:
            noise = batch.actions.clone().normal_(0, model.target_policy_noise)
            noise = noise.clamp(-model.target_noise_clip, model.target_noise_clip)
            next_action = (model.actor_target(batch.next_observations) + noise).clamp(-1, 1)
            q_next = th.cat(model.critic_target(batch.next_observations, next_action), 1)
            next_value = th.min(q_next, 1, keepdim=True)[0]
        return batch.rewards + model.gamma * (1 - batch.dones) * next_value


@pytest.mark.parametrize("cls", PER_CLASSES)
def test_the_loss_on_a_fixed_batch_is_the_weighted_hand_computation_and_priorities_move(cls: type) -> None:
    model = make_model(cls, learning_starts=10**6).learn(150)
    model.set_logger(configure(None, []))
    th.manual_seed(0)
    batch = fixed_batch(model)
    weights = batch.weights.flatten().numpy()
    assert weights.max() <= 1.0 and weights.max() > 2 * weights.min()  # visibly non-uniform
    batch.dones[::5] = 1.0  # some terminal transitions too
    target = hand_target(model, batch, seed=9).flatten().numpy().astype(np.float64)
    with th.no_grad():
        q = [c.flatten().numpy().astype(np.float64) for c in model.critic(batch.observations, batch.actions)]
    assert len(q) == (1 if cls is PERDDPG else 2)
    scale = 0.5 if cls is PERSAC else 1.0
    expected_loss = scale * sum(np.mean(weights * (target - qk) ** 2) for qk in q)
    unweighted = scale * sum(np.mean((target - qk) ** 2) for qk in q)
    expected_priorities = (np.max([np.abs(target - qk) for qk in q], axis=0) + model.eps) ** model.alpha
    before = model.replay_buffer.engine.priorities(batch.indices.numpy())

    model.replay_buffer.sample = lambda *args, **kwargs: batch
    th.manual_seed(9)
    model.train(gradient_steps=1, batch_size=64)
    loss = model.logger.name_to_value["train/critic_loss"]
    assert loss == pytest.approx(expected_loss, rel=1e-5) and not math.isclose(loss, unweighted, rel_tol=1e-3)
    # Duplicate indices in the batch: the engine keeps the last one's priority, as does this dict.
    last = {int(i): p for i, p in zip(batch.indices, expected_priorities, strict=True)}
    after = model.replay_buffer.engine.priorities(np.array(list(last)))
    np.testing.assert_allclose(after, list(last.values()), rtol=1e-4)
    assert not np.allclose(model.replay_buffer.engine.priorities(batch.indices.numpy()), before)


@pytest.mark.parametrize("n_steps", [1, 3])
@pytest.mark.parametrize("cls", PER_CLASSES)
def test_with_all_weights_one_a_gradient_step_is_exactly_sb3s(cls: type, n_steps: int) -> None:
    per = make_model(cls, seed=3, learning_starts=10**6, n_steps=n_steps).learn(100)
    sb3 = make_model(SB3_OF[cls], seed=3, learning_starts=10**6, n_steps=n_steps).learn(100)
    for model in (per, sb3):
        model.set_logger(configure(None, []))
    assert_same_state(per, sb3)
    before = state_of(per)
    batch = per.replay_buffer.sample(64, beta=0.0)  # beta 0: every weight exactly 1
    assert th.equal(batch.weights, th.ones(64, 1))
    batch.dones[::4] = 1.0
    if n_steps == 1:
        assert batch.discounts is None
    else:  # Pendulum's episodes last 200 steps: every row sums 3 rewards; cut some short as an episode end does
        assert th.equal(batch.discounts, th.full((64, 1), np.float32(0.99**3)))
        batch.discounts[::3] = 0.99
    per.replay_buffer.sample = lambda *args, **kwargs: batch
    sb3.replay_buffer.sample = lambda *args, **kwargs: ReplayBufferSamples(*batch[:6])
    for model in (per, sb3):
        th.manual_seed(21)
        model.train(gradient_steps=2, batch_size=64)  # two: TD3 updates its actor and targets every second step
    assert_same_state(per, sb3)
    changed = [k for k, v in state_of(per).items() if k in before and not th.equal(v, before[k])]
    assert any(k.startswith("policy.actor.") for k in changed) and any("critic_target" in k for k in changed)
    assert per.logger.name_to_value["train/critic_loss"] == sb3.logger.name_to_value["train/critic_loss"]


@pytest.mark.parametrize("device", ["cpu", *(["cuda"] if th.cuda.is_available() else [])])
def test_tensors_are_on_the_buffers_device(device: str) -> None:
    model = make_model(PERTD3, learning_starts=50, device=device).learn(100)
    samples = model.replay_buffer.sample(32)
    for tensor in tensors(samples):
        assert tensor.device.type == device
    assert next(model.policy.parameters()).device.type == device


# --- the benchmark script -----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_the_sb3_benchmark_runs_on_a_tiny_budget(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "sb3_bench.py"), "--tiny", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "sb3.json").read_text())
    for clock in result["overhead"]["clocks"].values():
        assert set(clock["steps_per_second"]) == {"TD3 (SB3 uniform)", "PERTD3 (pe_ddpg)"}
        medians = clock["median_steps_per_second"]
        assert math.isclose(clock["time_per_step_ratio"], medians["TD3 (SB3 uniform)"] / medians["PERTD3 (pe_ddpg)"])
    assert result["overhead"]["bar_met"] == (result["overhead"]["clocks"]["cpu"]["time_per_step_ratio"] <= 1.05)
    assert set(result["learning"]) == {"Pendulum-v1"}
    learning = result["learning"]["Pendulum-v1"]
    assert set(learning["runs"]) == {"TD3 (SB3 uniform)", "PERTD3 (pe_ddpg)"}
    for runs in learning["runs"].values():
        assert len(runs) == 2 and all(math.isfinite(run["mean_return"]) for run in runs)
    for summary in learning["summary"].values():
        low, high = summary["mean_return_ci95"]
        assert low <= summary["mean_return"] <= high
    table = (tmp_path / "sb3.md").read_text()
    assert "PER / uniform CPU time per step" in table and table.strip() in proc.stdout
    assert (tmp_path / "sb3_learning.png").stat().st_size > 1000
    # Another task joins the results, which keep the first one's.
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "sb3_bench.py"), "--tiny", "--part", "learning",
                           "--env", "InvertedPendulum-v5", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "sb3.json").read_text())
    assert set(again["learning"]) == {"Pendulum-v1", "InvertedPendulum-v5"}
    assert again["learning"]["Pendulum-v1"] == learning and again["overhead"] == result["overhead"]
    assert "Learning: InvertedPendulum-v5, 2 seeds" in (tmp_path / "sb3.md").read_text()
    assert (tmp_path / "sb3_learning_InvertedPendulum-v5.png").stat().st_size > 1000
