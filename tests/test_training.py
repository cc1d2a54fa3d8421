"""The training loop: smoke runs, determinism, resume, termination vs truncation, learning."""

from __future__ import annotations

import csv
import json
import platform
import re
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from pe_ddpg import CheckpointError, Config, ConfigError, RunError, load_buffer, preset, train
from pe_ddpg.checkpoint import latest_checkpoint

# Small networks and short episodes: a few hundred steps per run.
FAST = {"episodes": 3, "max_episode_steps": 100, "hidden_sizes": (32, 32), "checkpoint_every": 1}


def rows(run_dir: Path, drop: tuple[str, ...] = ("wall_seconds",)) -> list[dict[str, str]]:
    with (run_dir / "episodes.csv").open() as handle:
        return [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(handle)]


@pytest.mark.parametrize("algo", ["ddpg", "pe-ddpg"])
def test_smoke_run_writes_every_output(tmp_path: Path, algo: str) -> None:
    config = preset("thesis", algo=algo, **FAST)
    result = train(config, out=tmp_path / "run", progress=False)
    assert len(result.returns) == 3 and all(np.isfinite(result.returns))
    table = rows(tmp_path / "run", drop=())
    assert list(table[0]) == ["episode", "return", "steps", "total_steps", "wall_seconds", "td_abs_sum",
                              "td_abs_std", "critic_loss", "actor_loss", "beta"]
    assert [int(r["total_steps"]) for r in table] == [100, 200, 300]
    assert all(float(r["td_abs_sum"]) > 0 and float(r["wall_seconds"]) > 0 for r in table)
    assert float(table[-1]["beta"]) == pytest.approx(1.0)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["algo"] == algo
    checkpoint = latest_checkpoint(tmp_path / "run" / "checkpoints")
    assert checkpoint is not None and checkpoint.name == "episode-000003"
    buffer = load_buffer(checkpoint / "buffer.bin")
    assert len(buffer) == 300
    assert type(buffer).__name__ == ("PrioritizedReplayBuffer" if algo == "pe-ddpg" else "ReplayBuffer")


def test_the_same_seed_gives_the_same_returns(tmp_path: Path) -> None:
    config = preset("thesis", **FAST)
    first = train(config, out=tmp_path / "a", progress=False)
    second = train(config, out=tmp_path / "b", progress=False)
    other_seed = train(config.replace(seed=1), out=tmp_path / "c", progress=False)
    assert first.returns == second.returns
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    assert first.returns != other_seed.returns


@pytest.mark.parametrize("algo", ["ddpg", "pe-ddpg"])
def test_a_resumed_run_equals_one_never_stopped(tmp_path: Path, algo: str) -> None:
    config = preset("thesis", algo=algo, **{**FAST, "episodes": 4, "checkpoint_every": 3})
    train(config, out=tmp_path / "whole", progress=False)
    train(config, out=tmp_path / "parts", progress=False, stop_after=2)
    assert len(rows(tmp_path / "parts")) == 2
    resumed = train(config, out=tmp_path / "parts", progress=False, resume=True)
    assert len(resumed.returns) == 4
    assert rows(tmp_path / "parts") == rows(tmp_path / "whole")


@pytest.mark.slow
def test_resume_redoes_the_episodes_after_the_last_checkpoint(tmp_path: Path) -> None:
    config = preset("thesis", **{**FAST, "episodes": 4, "checkpoint_every": 2})
    train(config, out=tmp_path / "whole", progress=False)
    train(config, out=tmp_path / "crashed", progress=False, stop_after=2)
    train(config.replace(episodes=3), out=tmp_path / "crashed", progress=False, resume=True)
    # Episode 3 ran, but the last checkpoint is from episode 2 (as after a crash).
    shutil.rmtree(tmp_path / "crashed" / "checkpoints" / "episode-000003")
    train(config, out=tmp_path / "crashed", progress=False, resume=True)
    assert rows(tmp_path / "crashed") == rows(tmp_path / "whole")


def test_resume_refuses_a_checkpoint_of_another_run(tmp_path: Path) -> None:
    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False)
    for change in ({"algo": "ddpg"}, {"seed": 3}, {"batch_size": 32}, {"env_id": "MountainCarContinuous-v0"}):
        with pytest.raises(CheckpointError, match=f"{next(iter(change))}="):
            train(config.replace(**change), out=tmp_path / "run", progress=False, resume=True)
    # More episodes is a continuation, not another run.
    assert len(train(config.replace(episodes=4), out=tmp_path / "run", progress=False, resume=True).returns) == 4


def test_resume_without_a_checkpoint_never_writes_over_a_run_of_other_settings(tmp_path: Path) -> None:
    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False)
    shutil.rmtree(tmp_path / "run" / "checkpoints")  # as in a fresh clone of results/
    before = rows(tmp_path / "run", drop=())
    for change, made in (({"seed": 1}, "seed=0 (this run: 1)"), ({"episodes": 4}, "episodes=3 (this run: 4)")):
        with pytest.raises(CheckpointError, match=rf"holds a run made with {re.escape(made)} and no checkpoint"):
            train(config.replace(**change), out=tmp_path / "run", progress=False, resume=True)
        assert rows(tmp_path / "run", drop=()) == before and not (tmp_path / "run" / "checkpoints").exists()
    # The same settings: the run is done again from its start, to the same episodes.
    train(config, out=tmp_path / "run", progress=False, resume=True)
    assert rows(tmp_path / "run") == [{k: v for k, v in row.items() if k != "wall_seconds"} for row in before]


def test_resume_refuses_a_checkpoint_past_the_budget(tmp_path: Path) -> None:
    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False)
    before = rows(tmp_path / "run", drop=())
    with pytest.raises(CheckpointError, match="the run is 3 episodes in, past this run's budget of 2 episodes"):
        train(config.replace(episodes=2), out=tmp_path / "run", progress=False, resume=True)
    assert rows(tmp_path / "run", drop=()) == before


def test_a_run_being_written_by_another_process_is_refused(tmp_path: Path) -> None:
    from pe_ddpg._lock import release, try_lock

    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False, stop_after=1)
    before = rows(tmp_path / "run", drop=())
    # The lock belongs to the open file (flock, msvcrt.locking), so another open of it stands for another process.
    other = (tmp_path / "run" / ".lock").open("ab")
    try:
        assert try_lock(other)
        with pytest.raises(RunError, match="run is in use: another process is writing this run"):
            train(config, out=tmp_path / "run", progress=False, resume=True)
        assert rows(tmp_path / "run", drop=()) == before
    finally:
        release(other)
    # A run that fails before its first episode, in a folder that was there, takes its lock file with it.
    (tmp_path / "given").mkdir()
    with pytest.raises(RuntimeError, match="the plant's sensor failed"):
        train(config.replace(env_id="toy_envs:PeDdpgTest/Broken-v0"), out=tmp_path / "given", progress=False)
    assert not (tmp_path / "given" / ".lock").exists()
    # Discarding a run removes the folders made for it, but not another run made in one of them meanwhile.
    from pe_ddpg.run_folder import RunFolder

    first = RunFolder.create(tmp_path / "fresh" / "runs" / "a", config, resume=False)
    second = RunFolder.create(tmp_path / "fresh" / "runs" / "b", config, resume=False)
    first.discard()
    assert sorted(p.name for p in (tmp_path / "fresh" / "runs").iterdir()) == ["b"]
    second.discard()  # its own folder only: "fresh/runs" was there when it was made
    assert list((tmp_path / "fresh" / "runs").iterdir()) == []
    # Released, the run continues; and a finished run holds no lock.
    assert len(train(config, out=tmp_path / "run", progress=False, resume=True).returns) == 3
    again = (tmp_path / "run" / ".lock").open("ab")
    try:
        assert try_lock(again)
    finally:
        release(again)


def test_an_existing_run_is_not_overwritten(tmp_path: Path) -> None:
    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False)
    before = rows(tmp_path / "run", drop=())
    with pytest.raises(ConfigError, match="already holds a run"):
        train(config, out=tmp_path / "run", progress=False)
    assert rows(tmp_path / "run", drop=()) == before


class _TerminatesEveryOtherEpisode(gym.Env[np.ndarray, np.ndarray]):
    """Terminates at step 5 of odd episodes; even ones run into the time limit (8 steps).

    (train() resets once to seed the environment, so its episodes are 1, 2, 3, ...)
    """

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

    def __init__(self) -> None:
        self.episode = -1
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, object] | None = None):  # type: ignore[override]
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return np.array([self.episode * 100.0], np.float32), {}

    def step(self, action: np.ndarray):  # type: ignore[override]
        self.t += 1
        terminated = self.episode % 2 == 1 and self.t == 5
        return np.array([self.episode * 100.0 + self.t], np.float32), -float(abs(action[0])), terminated, False, {}


gym.register("PeDdpgTest/TerminatesEveryOtherEpisode-v0", entry_point=_TerminatesEveryOtherEpisode,
             max_episode_steps=8)


def test_only_termination_is_stored_as_terminal(tmp_path: Path) -> None:
    config = preset("default", env_id="PeDdpgTest/TerminatesEveryOtherEpisode-v0", episodes=4,
                    hidden_sizes=(8, 8), batch_size=4, random_steps=0, learning_starts=4)
    result = train(config, out=tmp_path / "run", progress=False)
    assert [int(r["steps"]) for r in result.episodes] == [5, 8, 5, 8]
    state = load_buffer(latest_checkpoint(tmp_path / "run" / "checkpoints") / "buffer.bin")._export_state()  # type: ignore[operator]
    obs, next_obs, terminated = state["rows"][:, 0], state["rows"][:, 3], state["rows"][:, 4]
    assert len(obs) == 26
    # The terminal step of each odd episode, and nothing else: the last steps of
    # the even episodes were truncated by the time limit and must bootstrap.
    assert sorted(next_obs[terminated == 1.0].tolist()) == [105.0, 305.0]
    assert set(next_obs[terminated == 0.0].tolist()) >= {208.0, 408.0}
    assert np.array_equal(obs[terminated == 1.0], [104.0, 304.0])


def test_tensorboard_scalars_are_written_or_the_missing_package_is_named(tmp_path: Path) -> None:
    config = preset("thesis", **{**FAST, "episodes": 2}, tensorboard=True)
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="needs the tensorboard package"):
            train(config, out=tmp_path / "run", progress=False)
        assert not (tmp_path / "run").exists()
        return
    train(config, out=tmp_path / "run", progress=False)
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))


@pytest.mark.slow
def test_the_default_preset_learns_pendulum(tmp_path: Path) -> None:
    # A random policy scores about -1200 per episode; the default preset, tuned to
    # learn fast, is far above that within 30 episodes (6000 steps).
    result = train(preset("default", episodes=30, seed=0), out=tmp_path / "run", progress=False)
    assert np.mean(result.returns[:5]) < -900
    assert np.mean(result.returns[-5:]) > -600


def test_a_step_budget_ends_the_run_at_that_step_and_resumes_exactly(tmp_path: Path) -> None:
    from pe_ddpg.study import is_finished, steps_recorded

    config = preset("thesis", steps=130, max_episode_steps=50, hidden_sizes=(8, 8), learning_starts=10,
                    checkpoint_every=1)
    result = train(config, out=tmp_path / "straight", progress=False)
    assert [row["steps"] for row in result.episodes] == [50, 50, 30]  # the third episode is cut at step 130
    assert result.episodes[-1]["total_steps"] == 130 and result.episodes[-1]["beta"] == 1.0
    assert is_finished(tmp_path / "straight", config) and steps_recorded(tmp_path / "straight") == 130
    torn = tmp_path / "torn"
    torn.mkdir()
    lines = (tmp_path / "straight" / "episodes.csv").read_text().splitlines(keepends=True)
    for cut in (4, len(",".join(lines[-1].split(",")[:4])) - 1):  # a run caught writing its row; inside total_steps
        (torn / "episodes.csv").write_text("".join(lines[:-1]) + lines[-1][:cut])
        assert steps_recorded(torn) == 100
    train(config, out=tmp_path / "resumed", progress=False, stop_after=1)
    assert not is_finished(tmp_path / "resumed", config)
    train(config, out=tmp_path / "resumed", progress=False, resume=True)
    strip = [{k: v for k, v in row.items() if k != "wall_seconds"} for row in result.episodes]
    assert [{k: v for k, v in row.items() if k != "wall_seconds"}
            for row in train(config, out=tmp_path / "resumed", progress=False, resume=True).episodes] == strip
    assert Config.parse_setting("steps=1e5") == ("steps", 100_000) and Config.parse_setting("steps=none")[1] is None
    assert Config.parse_setting("tensorboard=yes") == ("tensorboard", True)


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has a CUDA device")
def test_device_cuda_without_a_gpu_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"device='cuda', but torch .* finds no CUDA device"):
        train(preset("thesis", **FAST, device="cuda"), out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA device")
def test_the_learner_trains_on_cuda_and_its_checkpoint_loads_on_the_cpu(tmp_path: Path) -> None:
    from pe_ddpg import load_agent

    result = train(preset("thesis", **FAST, device="cuda"), out=tmp_path / "run", progress=False)
    assert len(result.returns) == 3 and next(result.agent.critic.parameters()).is_cuda
    agent, _ = load_agent(tmp_path / "run")
    assert not next(agent.critic.parameters()).is_cuda


def test_a_run_leaves_torch_process_settings_as_it_found_them(tmp_path: Path) -> None:
    import sys

    def flushes() -> bool:
        return sys.float_info.min / 2.0 == 0.0

    threads = torch.get_num_threads()
    assert not flushes()  # this process's default
    seen: list[tuple[int, bool]] = []
    config = preset("default", **{**FAST, "episodes": 1, "torch_threads": 2, "flush_denormals": True})
    train(config, out=tmp_path / "run", progress=False,
          on_episode=lambda _: seen.append((torch.get_num_threads(), flushes())))
    assert seen == [(2, True)]  # the run had its settings
    assert (torch.get_num_threads(), flushes()) == (threads, False)  # and put back the caller's


COMMITTED = Path(__file__).resolve().parent.parent / "results" / "default" / "runs"


def _pinned_torch() -> str:
    pins = (Path(__file__).resolve().parent.parent / "requirements" / "cpu.txt").read_text().split()
    return next(pin.split("==")[1] for pin in pins if pin.startswith("torch=="))


# The CPU on which this test last remade the committed runs bit for bit (2026-12-15), as /proc/cpuinfo names it.
# An AMD EPYC (2026-12-18) rounds the matrix products differently from the first update on: the same rows to
# about 1e-9 at first, the difference growing with the updates.
REFERENCE_CPU = "Intel(R) Xeon(R) Processor"


def _cpu_model() -> str:
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    model = re.search(r"^model name\s*:\s*(.*)$", info, re.MULTILINE)
    return model.group(1).strip() if model else ""


@pytest.mark.skipif(torch.__version__.split("+")[0] != _pinned_torch() or platform.machine() != "x86_64",
                    reason="results/ were computed with requirements/cpu.txt's torch on x86-64; other builds round "
                           "differently")
@pytest.mark.parametrize("algo", ["ddpg", "pe-ddpg"])
@pytest.mark.slow
def test_the_committed_runs_still_come_out_of_the_code(tmp_path: Path, algo: str) -> None:
    """New learners and variants must leave DDPG's and PE-DDPG's results as they are: the first episodes of a run
    in results/, remade from its config.json (written before TD3, n-step returns and the other variants existed), are
    its episodes.csv's rows, the updates of episodes 5 to 7 included (learning starts at step 1,000).

    To the last digit on the reference CPU. Elsewhere the vector units round the matrix products differently, and
    the rows agree to rounding only: episodes 1-4 (random actions, no update) exactly, DDPG's 7 to 1e-4 relative,
    PE-DDPG's to 1e-6 until its first updates have moved the priorities (episode 5) and in their returns after
    that, since priorities that differ in the last digits draw other minibatches and its losses part (by 13% at
    episode 7 on an AMD EPYC). A change of the algorithm moves the rows by far more."""
    committed = COMMITTED / f"{algo}-seed00"
    config = Config.from_dict(json.loads((committed / "config.json").read_text()))
    train(config, out=tmp_path / "run", progress=False, stop_after=7)
    remade, reference = rows(tmp_path / "run"), rows(committed)[:7]
    if _cpu_model() == REFERENCE_CPU:
        assert remade == reference
        return
    assert remade[:4] == reference[:4]
    assert [row.keys() for row in remade] == [row.keys() for row in reference]
    for episode, (mine, theirs) in enumerate(zip(remade, reference, strict=True), start=1):
        for column in ("episode", "steps", "total_steps", "beta"):
            assert mine[column] == theirs[column]
        close = list(mine) if algo == "ddpg" or episode <= 5 else ["return"]
        tolerance = 1e-4 if algo == "ddpg" else 1e-6
        for column in close:
            if column not in ("episode", "steps", "total_steps", "beta"):
                assert float(mine[column]) == pytest.approx(float(theirs[column]), rel=tolerance, nan_ok=True), \
                    (episode, column)
