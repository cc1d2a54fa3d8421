"""Training on a real-time plant: the control loop at its period, the learner in a thread beside it or inline.

Nothing here asserts a time: how well a period is kept is the benchmark's to measure (bench/realtime_bench.py).
What is asserted is what must hold on any machine: the columns and their sense, the learner's updates, the pause
around a checkpoint, failures that end the run, no thread left, and runs that resume.
"""

from __future__ import annotations

import csv
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pe_ddpg import ReplayBuffer, preset, train
from pe_ddpg.agent import Agent
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint
from pe_ddpg.loop_learner import BackgroundLearner, LearnerError
from pe_ddpg.run_folder import EPISODE_COLUMNS, REALTIME_COLUMNS
from pe_ddpg.stats import BetaSchedule
from processes import child_process

# 100 Hz Pendulum, 60-step episodes (0.6 s of plant time each), small networks.
PLANT: dict[str, Any] = {"realtime": 0.01, "episodes": 3, "max_episode_steps": 60, "hidden_sizes": (32, 32),
                         "batch_size": 32, "buffer_size": 10_000, "learning_starts": 50, "random_steps": 50,
                         "checkpoint_every": 1}


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


def learner_threads() -> list[threading.Thread]:
    return [thread for thread in threading.enumerate() if thread.name == "pe_ddpg-learner"]


@pytest.mark.parametrize("learner", ["async", "sequential"])
def test_a_real_time_run_writes_its_timing_and_resumes(tmp_path: Path, learner: str) -> None:
    config = preset("default", **PLANT, realtime_learner=learner)
    result = train(config, out=tmp_path / "run", progress=False)
    assert learner_threads() == []
    table = rows(tmp_path / "run")
    assert list(table[0]) == [*EPISODE_COLUMNS, *REALTIME_COLUMNS]
    for row in table:
        median, p99, worst = (float(row[f"period_{q}_ms"]) for q in ("median", "p99", "max"))
        assert 0 < median <= p99 <= worst and float(row["period_error_p99_ms"]) >= 0
        assert float(row["late_per_1000"]) >= 0 and float(row["updates_per_second"]) >= 0
    # The task integrates over the period: Pendulum at 100 Hz, its reward a cost per 1/20 s scaled by 0.01/0.05.
    steps = [int(row["steps"]) for row in table]
    assert all(1 <= count <= 60 for count in steps) and int(table[-1]["total_steps"]) == sum(steps)
    # (A step's reward is at least -16.3 unscaled; late steps add the missed periods', 60 plant steps at most.
    # Unscaled, the random first episode would score about -6 a step.)
    assert all(float(row["return"]) >= -16.3 * 0.2 * 60 for row in table)
    updates = result.metrics["updates"]
    if learner == "sequential":  # Algorithm 1: one update per step from learning_starts on
        assert updates == sum(steps) - PLANT["learning_starts"] + 1
    else:  # as many as it can from the step learning starts: at least one, on any machine
        assert updates >= 1 and float(table[-1]["updates_per_second"]) > 0
    assert result.metrics["period_ms"] == 10.0 and math.isfinite(result.metrics["period_p99_ms"])

    resumed = train(config.replace(episodes=4), out=tmp_path / "run", resume=True, progress=False)
    assert [row["return"] for row in rows(tmp_path / "run")[:3]] == [row["return"] for row in table]
    assert len(resumed.episodes) == 4 and learner_threads() == []


def test_an_async_run_that_fails_leaves_no_learner_thread(tmp_path: Path) -> None:
    # The task (which has no dt: it steps as it is, every period) raises in its 30th step, while the learner
    # thread updates beside the loop.
    config = preset("default", **{**PLANT, "env_id": "toy_envs:PeDdpgTest/Broken-v0", "max_episode_steps": None,
                                  "learning_starts": 10, "random_steps": 10, "realtime": 0.002})
    with pytest.raises(RuntimeError, match="the plant's sensor failed"):
        train(config, out=tmp_path / "run", progress=False)
    assert learner_threads() == []


def _filled_buffer(count: int) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(1000, 3, 1, seed=0)
    for _ in range(count):
        buffer.add(rng.standard_normal(3), rng.uniform(-1, 1, 1), -1.0, rng.standard_normal(3), False)
    return buffer


def _actor_weights(network: torch.nn.Module) -> list[np.ndarray]:
    return [parameter.detach().cpu().numpy().copy() for parameter in network.parameters()]


def test_the_background_learner_updates_pauses_and_publishes_its_weights() -> None:
    torch.manual_seed(0)
    agent = Agent(3, 1, hidden_sizes=(16, 16))
    learner = BackgroundLearner(agent, _filled_buffer(200), BetaSchedule(0.4, 1000), batch_size=16,
                                learning_starts=100)
    before = _actor_weights(agent.actor)
    obs = np.zeros(3, dtype=np.float32)
    with learner.running():
        learner.step_taken(99)
        time.sleep(0.2)
        assert learner.updates == 0  # not before learning_starts
        learner.step_taken(100)
        deadline = time.monotonic() + 60
        while learner.updates < 5:
            assert time.monotonic() < deadline, "the learner never updated"
            time.sleep(0.01)
        with learner.paused():
            held = learner.updates
            time.sleep(0.2)
            assert learner.updates == held  # still while paused
            # What the loop acts with is the learner's newest actor once it has taken it.
            learner.act(obs)
            for acting, trained in zip(learner._acting, _actor_weights(agent.actor), strict=True):
                np.testing.assert_array_equal(acting, trained)
            with torch.inference_mode():
                expected = agent.actor(torch.as_tensor(obs)).numpy()
            np.testing.assert_allclose(learner.act(obs), expected, rtol=1e-5, atol=1e-6)
        assert any(not np.array_equal(a, b) for a, b in zip(before, _actor_weights(agent.actor), strict=True))
        stats = learner.take_stats()
        assert stats.updates >= held and learner.take_stats().updates < stats.updates + 1000
        deadline = time.monotonic() + 60
        while learner.updates == held:  # and on again after the pause
            assert time.monotonic() < deadline, "the learner did not resume after the pause"
            time.sleep(0.01)
    assert learner_threads() == []


class _FailingBuffer:
    def sample(self, batch_size: int, *, beta: float) -> Any:
        raise OSError("the replay went away")


def test_a_failing_learner_ends_the_control_loop_with_its_error() -> None:
    agent = Agent(3, 1, hidden_sizes=(8, 8))
    learner = BackgroundLearner(agent, _FailingBuffer(), BetaSchedule(0.4, 100),  # type: ignore[arg-type]
                                batch_size=4, learning_starts=1)
    def control_loop() -> None:
        with learner.running():
            learner.step_taken(1)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                learner.step_taken(2)
                time.sleep(0.01)

    with pytest.raises(LearnerError, match="the replay went away"):
        control_loop()
    assert learner_threads() == []


def test_an_interrupt_stops_the_learner_too_and_the_run_resumes(tmp_path: Path) -> None:
    # Ctrl-C raises KeyboardInterrupt in the control loop's thread, as this callback does after episode 2.
    def interrupt(record: dict[str, float]) -> None:
        if record["episode"] == 2:
            raise KeyboardInterrupt

    config = preset("default", **{**PLANT, "episodes": 50})
    with pytest.raises(KeyboardInterrupt):
        train(config, out=tmp_path / "run", progress=False, on_episode=interrupt)
    assert learner_threads() == []
    assert len(rows(tmp_path / "run")) == 2 and latest_checkpoint(tmp_path / "run" / "checkpoints") is not None
    resumed = train(config.replace(episodes=3), out=tmp_path / "run", resume=True, progress=False)
    assert len(resumed.episodes) == 3 and learner_threads() == []


@pytest.mark.skipif(sys.platform == "win32", reason="sends SIGINT")
@pytest.mark.parametrize(("interrupt", "code", "said"), [(signal.SIGINT, 130, "interrupted"),
                                                         (signal.SIGTERM, 143, "terminated")])
@pytest.mark.slow
def test_an_interrupt_stops_the_control_loop_and_the_learner_and_the_run_resumes(
        tmp_path: Path, interrupt: int, code: int, said: str) -> None:
    run = tmp_path / "run"
    # No periodic checkpoint after the first: the one found afterwards is the interrupt's.
    plant = ["--realtime", "0.005", "--preset", "thesis", "--set", "max_episode_steps=40", "--set",
             "hidden_sizes=8,8", "--set", "learning_starts=20", "--set", "random_steps=20", "--set",
             "checkpoint_every=1000", "--quiet"]
    command = [sys.executable, "-m", "pe_ddpg", "train", "--episodes", "1000", "--out", str(run), *plant]
    with child_process(command, stderr=subprocess.PIPE) as child:
        deadline = time.monotonic() + 120
        while not (run / "episodes.csv").exists() or len(rows(run)) < 2:
            assert child.poll() is None and time.monotonic() < deadline, "the run never finished 2 episodes"
            time.sleep(0.02)
        recorded = len(rows(run))
        sent = time.monotonic()
        child.send_signal(interrupt)  # in the middle of an episode: a 40-step episode takes 0.2 s of plant time
        _, err = child.communicate(timeout=60)  # a learner thread left running would keep the process alive
        took = time.monotonic() - sent
    assert child.returncode == code
    assert err == f"pe-ddpg: {said} (a run continues from its last checkpoint with --resume)\n"
    assert took < 30.0  # Slurm's wait between SIGTERM and SIGKILL
    saved = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    assert saved.episodes_done == len(rows(run)) >= recorded
    done = subprocess.run([sys.executable, "-m", "pe_ddpg", "train", "--episodes", str(saved.episodes_done + 2),
                           "--out", str(run), "--resume"], capture_output=True, text=True, check=False, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f"{saved.episodes_done + 2} episodes" in done.stdout
    assert "real time at 5 ms: achieved period median" in done.stdout
    # Every episode once: numbered in order, each one's steps following the one before's.
    table = rows(run)
    assert [int(row["episode"]) for row in table] == list(range(1, saved.episodes_done + 3))
    totals = [int(row["total_steps"]) for row in table]
    assert totals == [sum(int(row["steps"]) for row in table[:k + 1]) for k in range(len(table))]
