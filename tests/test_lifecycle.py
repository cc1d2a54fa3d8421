"""A run's life in every mode: an interrupt in the middle of an episode ends with a checkpoint of every finished
episode, and the run resumes from it as if it had not stopped."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import re
import signal
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pe_ddpg import Config, preset, train
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint
from processes import child_process

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="sends itself SIGTERM")

sys.path.insert(0, str(Path(__file__).parent))
import toy_envs  # noqa: E402,F401  (registers the tasks)

# 25-step episodes of a task that signals its own process at the steps PE_DDPG_TEST_SIGNALS names: step 60 is in
# the middle of episode 3 (steps 51 to 75).
TASK = {"env_id": "PeDdpgTest/Interrupting-v0", "max_episode_steps": 25, "hidden_sizes": (8, 8), "batch_size": 16,
        "random_steps": 20, "learning_starts": 20, "checkpoint_every": 2, "episodes": 5}


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


@contextlib.contextmanager
def interrupts_raise() -> Iterator[list[int]]:
    """SIGINT and SIGTERM raise KeyboardInterrupt in the block, as under the command line; the signals that reached
    the handler, in order. The handlers before it are put back after."""
    received: list[int] = []

    def handler(number: int, frame: types.FrameType | None) -> None:
        received.append(number)
        raise KeyboardInterrupt

    previous = {number: signal.signal(number, handler) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for number, handler_before in previous.items():
            signal.signal(number, handler_before)


def interrupted_run(config: Config, run: Path, signals: str, monkeypatch: pytest.MonkeyPatch,
                    **options: object) -> list[int]:
    """``config`` trained into ``run`` with the task signalling at ``signals``; the signals the caller's handler
    received (the run ends with its KeyboardInterrupt)."""
    monkeypatch.setenv("PE_DDPG_TEST_SIGNALS", signals)
    with interrupts_raise() as received, pytest.raises(KeyboardInterrupt):
        train(config, out=run, progress=False, **options)  # type: ignore[arg-type]
    monkeypatch.delenv("PE_DDPG_TEST_SIGNALS")
    return received


def returns_and_steps(run: Path) -> list[tuple[str, str]]:
    return [(row["return"], row["steps"]) for row in rows(run)]


MODES: dict[str, Callable[[Config], Config]] = {
    "single-process": lambda config: config,
    "real-time": lambda config: config.replace(realtime=0.002),
}


@pytest.mark.parametrize("interrupt", ["SIGTERM", "SIGINT"])
def test_an_interrupt_mid_episode_finishes_it_checkpoints_and_the_run_resumes_as_unbroken(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, interrupt: str) -> None:
    config = preset("thesis", **TASK)
    run = tmp_path / "run"
    received = interrupted_run(config, run, f"60:{interrupt}", monkeypatch)
    # The episode in progress was finished, then the checkpoint written, then the signal acted, once.
    assert received == [getattr(signal, interrupt)]
    assert len(rows(run)) == 3
    saved = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    assert (saved.episodes_done, saved.total_steps) == (3, 75)
    assert len(train(config, out=run, resume=True, progress=False).episodes) == 5
    train(config, out=tmp_path / "unbroken", progress=False)
    assert returns_and_steps(run) == returns_and_steps(tmp_path / "unbroken")
    assert [row["total_steps"] for row in rows(run)] == [str(25 * k) for k in range(1, 6)]


def test_a_real_time_run_interrupted_mid_episode_resumes_with_every_episode_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = MODES["real-time"](preset("thesis", **TASK))
    run = tmp_path / "run"
    assert interrupted_run(config, run, "60:SIGTERM", monkeypatch) == [signal.SIGTERM]
    assert len(rows(run)) == 3
    assert read_checkpoint(latest_checkpoint(run / "checkpoints")).episodes_done == 3  # type: ignore[arg-type]
    resumed = train(None, out=run, resume=True, progress=False)  # the settings from the run's config.json
    assert resumed.config == config
    table = rows(run)
    assert [row["episode"] for row in table] == ["1", "2", "3", "4", "5"]
    # Each episode's steps follow the one before's: none is recorded twice, none is missing.
    totals = [int(row["total_steps"]) for row in table]
    assert totals == [sum(int(row["steps"]) for row in table[:k + 1]) for k in range(5)]


@pytest.mark.parametrize("mode", list(MODES))
def test_an_episode_not_over_within_the_grace_is_cut_short_and_named(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, mode: str) -> None:
    config = MODES[mode](preset("thesis", **TASK, interrupt_grace=0.0))
    run = tmp_path / "run"
    with caplog.at_level(logging.WARNING, logger="pe_ddpg"):
        assert interrupted_run(config, run, "60:SIGTERM", monkeypatch) == [signal.SIGTERM]
    [message] = caplog.messages
    said = re.fullmatch(r"SIGTERM came during episode 3 and it was not over 0 s later \(interrupt_grace\): it is "
                        r"not recorded, and a resumed run plays it again \((\d+) of its steps are in the replay\)",
                        message)
    assert said is not None, message
    cut = int(said.group(1))
    table = rows(run)
    assert len(table) == 2
    saved = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    # The finished episodes, and everything learned since: the cut episode's steps are in the replay.
    assert (saved.episodes_done, saved.total_steps) == (2, int(table[-1]["total_steps"]) + cut)
    assert len(saved.buffer) == saved.total_steps
    if mode == "single-process":
        assert cut == 10  # the signal came in step 60, and the grace was over before step 61
    train(config, out=run, resume=True, progress=False)
    table = rows(run)
    assert [row["episode"] for row in table] == ["1", "2", "3", "4", "5"]
    assert int(table[2]["total_steps"]) == saved.total_steps + int(table[2]["steps"])


def test_a_second_interrupt_acts_at_once_and_leaves_the_last_checkpoint(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = preset("thesis", **TASK, interrupt_grace=600.0)
    run = tmp_path / "run"
    received = interrupted_run(config, run, "60:SIGTERM,61:SIGTERM", monkeypatch)
    assert received == [signal.SIGTERM]  # the second, at once: the first is held by the run until its checkpoint
    assert len(rows(run)) == 2
    # The newest checkpoint is the periodic one of episode 2, intact; the run resumes from it.
    saved = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    assert (saved.episodes_done, saved.total_steps) == (2, 50)
    assert len(train(config, out=run, resume=True, progress=False).episodes) == 5


def test_handlers_are_put_back_and_an_ignored_interrupt_stays_ignored(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PE_DDPG_TEST_SIGNALS", "30:SIGINT")
    with interrupts_raise():
        handler = signal.getsignal(signal.SIGTERM)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            result = train(preset("thesis", **TASK), out=tmp_path / "run", progress=False)
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        finally:
            signal.signal(signal.SIGINT, previous)
        assert signal.getsignal(signal.SIGTERM) is handler
    assert len(result.episodes) == 5


@pytest.mark.parametrize(("seconds", "written"), [(None, [5]), (1e-6, [1, 2, 3, 4, 5])])
def test_checkpoint_seconds_adds_a_checkpoint_by_wall_time(tmp_path: Path, seconds: float | None,
                                                           written: list[int]) -> None:
    config = preset("thesis", **{**TASK, "checkpoint_every": 100}, checkpoint_seconds=seconds, keep_checkpoints=10)
    train(config, out=tmp_path / "run", progress=False)
    assert sorted(int(path.name.split("-")[1]) for path in (tmp_path / "run" / "checkpoints").iterdir()) == written


# Slurm's default wait between SIGTERM and SIGKILL (KillWait): what an interrupted run's end must fit in.
SLURM_KILL_WAIT = 30.0
SETTINGS = ["--set", "max_episode_steps=100", "--set", "hidden_sizes=8,8", "--set", "random_steps=50",
            "--set", "learning_starts=50", "--set", "batch_size=32", "--set", "checkpoint_every=1000", "--set",
            "noise=ou", "--quiet"]


def sigterm_mid_episode(command: list[str], run: Path, after: int) -> tuple[float, int, str]:
    """``command`` run until ``run`` holds ``after`` episodes, then SIGTERM (in the next episode); the seconds from
    the signal to the exit, the episodes recorded when the signal was sent, and standard error."""
    with child_process(command, stderr=subprocess.PIPE) as child:
        deadline = time.monotonic() + 120
        while not (run / "episodes.csv").exists() or len(rows(run)) < after:
            assert child.poll() is None and time.monotonic() < deadline, child.communicate()[1]
            time.sleep(0.02)
        recorded = len(rows(run))
        sent = time.monotonic()
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=2 * SLURM_KILL_WAIT)
        took = time.monotonic() - sent
    assert child.returncode == 143, err
    return took, recorded, err


def test_sigterm_checkpoints_and_resume_alone_continues_with_the_runs_settings(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pe_ddpg.cli import main

    run = tmp_path / "run"
    command = [sys.executable, "-m", "pe_ddpg", "train", "--preset", "thesis", "--episodes", "4", "--seed", "3",
               "--out", str(run), *SETTINGS]
    took, recorded, err = sigterm_mid_episode(command, run, after=1)
    assert err == "pe-ddpg: terminated (a run continues from its last checkpoint with --resume)\n"
    assert took < SLURM_KILL_WAIT
    # Every finished episode, the one in progress when the signal came among them, is in the checkpoint.
    saved = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    assert saved.episodes_done == len(rows(run)) >= recorded
    # --resume alone (in this process: what it reads was written by the one that was stopped): the settings are
    # the run's, and the run goes on to its own budget.
    assert main(["train", "--out", str(run), "--resume"]) == 0
    assert "4 episodes" in capsys.readouterr().out
    config = Config.from_dict(json.loads((run / "config.json").read_text()))
    assert (config.hidden_sizes, config.random_steps, config.noise, config.seed) == ((8, 8), 50, "ou", 3)
    train(config, out=tmp_path / "unbroken", progress=False)
    assert returns_and_steps(run) == returns_and_steps(tmp_path / "unbroken")


def test_resume_refuses_a_setting_given_again_that_differs_and_lets_the_budget_grow(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pe_ddpg.cli import main

    run = tmp_path / "run"
    small = ["--set", "max_episode_steps=20", "--set", "hidden_sizes=8,8", "--set", "learning_starts=5", "--quiet"]
    assert main(["train", "--preset", "thesis", "--episodes", "2", "--out", str(run), *small]) == 0
    with pytest.raises(SystemExit) as refused:
        main(["train", "--out", str(run), "--resume", "--set", "hidden_sizes=16,16", "--set", "learning_starts=5"])
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("pe-ddpg: error: cannot resume from ") and \
        "it was made with hidden_sizes=(8, 8) (this run: (16, 16))" in err and "learning_starts" not in err, err
    assert main(["train", "--out", str(run), "--resume", "--episodes", "3", "--set", "learning_starts=5"]) == 0
    assert len(rows(run)) == 3
    assert json.loads((run / "config.json").read_text())["episodes"] == 3
