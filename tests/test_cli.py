"""The pe-ddpg command: bad arguments get one line and exit code 2; good ones train and evaluate."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pe_ddpg.cli import main


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(args)
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(("args", "message"), [
    (["--env", "NoSuchEnv-v0"], "cannot make environment 'NoSuchEnv-v0'"),
    (["--env", "CartPole-v1"], "Discrete action space"),
    (["--set", "batch_size=0"], "batch_size must be positive"),
    (["--set", "buffer_size=-5"], "buffer_size must be positive"),
    (["--set", "actor_lr=0"], "actor_lr must be positive"),
    (["--set", "critic_lr=-1e-3"], "critic_lr must be positive"),
    (["--episodes", "0"], "episodes must be positive"),
    (["--set", "buffer_size=100"], "batch_size (256) is larger than buffer_size (100)"),
    (["--set", "no_such_setting=1"], "known key"),
    (["--set", "gamma=high"], "cannot read 'high' as float"),
    (["--set", "tau=2"], "tau must be in [0.0, 1.0]"),
])
def test_bad_arguments_exit_with_one_line(args: list[str], message: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["train", "--out", str(tmp_path / "run"), "--quiet", *args], capsys)
    assert code == 2
    assert err.startswith("pe-ddpg: error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "run").exists(), "a rejected run must not leave a folder behind"


def test_evaluate_of_a_missing_checkpoint_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["evaluate", "--checkpoint", str(tmp_path / "nothing")], capsys)
    assert code == 2 and err.count("\n") == 1 and "neither a checkpoint nor a run folder" in err


def test_train_then_resume_then_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    common = ["--preset", "thesis", "--set", "max_episode_steps=100", "--set", "hidden_sizes=16,16", "--quiet"]
    code, out, _ = run_cli(["train", "--algo", "ddpg", "--episodes", "2", "--out", str(run), *common], capsys)
    assert code == 0 and f"results in {run}" in out
    code, out, _ = run_cli(["train", "--algo", "ddpg", "--episodes", "3", "--out", str(run), "--resume", *common],
                           capsys)
    assert code == 0 and "3 episodes" in out
    code, _, err = run_cli(["train", "--algo", "pe-ddpg", "--episodes", "3", "--out", str(run), "--resume", *common],
                           capsys)
    assert code == 2 and "algo='ddpg'" in err
    code, out, _ = run_cli(["evaluate", "--checkpoint", str(run), "--episodes", "2", "--seed", "4"], capsys)
    assert code == 0 and "mean return" in out and "over 2 episodes" in out


def test_list_settings_shows_every_field_with_its_doc(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["train", "--list-settings"], capsys)
    assert code == 0
    assert "tau = 0.005" in out and "Soft target update" in out
    assert "alpha = 0.6" in out


def test_python_dash_m_runs_the_command() -> None:
    done = subprocess.run([sys.executable, "-m", "pe_ddpg", "--help"], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and "train" in done.stdout and "evaluate" in done.stdout
