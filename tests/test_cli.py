"""The pe-ddpg command: bad arguments get one line and exit code 2; good ones train and evaluate."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from damage import DAMAGES, Damage, named, tree_hash
from pe_ddpg import Config, ConfigError, preset, train
from pe_ddpg.checkpoint import latest_checkpoint
from pe_ddpg.cli import main
from pe_ddpg.progress import RunProgress
from pe_ddpg.study import steps_recorded
from processes import alive, child_process, descendants


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(args)
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


TINY = ["--preset", "thesis", "--set", "max_episode_steps=20", "--set", "hidden_sizes=8,8",
        "--set", "learning_starts=5", "--set", "checkpoint_every=1", "--quiet"]


def snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Every file and folder under ``folder`` with its mode and content: what "nothing changed" compares."""
    return {str(path.relative_to(folder)): (path.stat().st_mode, path.read_bytes() if path.is_file() else b"")
            for path in sorted(folder.rglob("*"))}


def one_line_error(code: int, err: str, expected_code: int, message: str) -> None:
    assert code == expected_code, err
    assert err.startswith("pe-ddpg: error: ") and message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err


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
    (["--seed", "-1"], "seed must be in [0, 2**63)"),
    (["--seed", str(2**63)], "seed must be in [0, 2**63)"),
    (["--set", "hidden_sizes=wide"], "cannot read 'wide'"),
    (["--set", "hidden_sizes=64"], "hidden_sizes needs two layer sizes"),
    (["--set", "max_episode_steps=0"], "max_episode_steps must be positive"),
    (["--set", "noise=pink"], "noise must be one of ou, gaussian"),
    (["--set", "weight_normalization=none"], "weight_normalization must be one of buffer, batch"),
    (["--set", "final_layer_init=zero"], "final_layer_init must be one of lillicrap, fan_in"),
    (["--set", "tensorboard=maybe"], "cannot read 'maybe' as bool"),
    (["--set", "alpha=nan"], "alpha must be a finite number >= 0"),
    (["--set", "checkpoint_every=0"], "checkpoint_every must be positive"),
    (["--set", "random_steps=-1"], "random_steps and learning_starts must be >= 0"),
    (["--set", "seed"], "expects key=value"),
    (["--free-actors"], "--free-actors: only for a distributed run (--actors N)"),
    (["--ratio-tolerance", "1000", "--shards", "1"], "--shards, --ratio-tolerance: only for a distributed run"),
    (["--shards", "0"], "--shards: only for a distributed run"),
    (["--actors", "2", "--set", "actors=none", "--shards", "2"], "--shards: only for a distributed run"),
    (["--realtime", "0"], "realtime must be a finite number of seconds above 0, got 0.0"),
    (["--realtime", "-0.01"], "realtime must be a finite number of seconds above 0, got -0.01"),
    (["--realtime", "nan"], "realtime must be a finite number of seconds above 0, got nan"),
    (["--realtime", "inf"], "realtime must be a finite number of seconds above 0, got inf"),
    (["--realtime", "0.01", "--actors", "2"], "realtime does not apply with actors"),
    (["--sequential"], "--sequential: only for a real-time run (--realtime PERIOD)"),
    (["--set", "realtime_learner=sequential"], "realtime_learner: only for a real-time run"),
    (["--set", "realtime=0.01", "--set", "realtime_learner=later"], "realtime_learner must be one of async, "),
    # Found in the first steps (the task's own step measured): the run that started is removed.
    (["--realtime", "1e-7", "--set", "buffer_size=1000", "--set", "batch_size=8", "--set", "hidden_sizes=8,8"],
     "per step (median of its first 10), not less than the real-time period of 0.0001 ms"),
    (["--set", "eval_every=0"], "eval_every must be positive"),
    (["--set", "eval_every=100", "--set", "eval_episodes=0"], "eval_episodes must be positive"),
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


@pytest.mark.slow
def test_python_dash_m_runs_the_command() -> None:
    done = subprocess.run([sys.executable, "-m", "pe_ddpg", "--help"], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and "train" in done.stdout and "evaluate" in done.stdout


@pytest.mark.parametrize(("args", "message"), [
    (["train", "--episodes", "many"], "argument --episodes: invalid int value: 'many'"),
    (["train", "--algo", "sac"], "argument --algo: invalid choice: 'sac'"),
    (["train", "--preset", "fast"], "argument --preset: invalid choice: 'fast'"),
    (["evaluate"], "the following arguments are required: --checkpoint"),
    (["sweep", "--out", "x", "--param", "tau"], "the following arguments are required: --values"),
    (["nosuchcommand"], "invalid choice: 'nosuchcommand'"),
])
def test_argparse_refusals_are_exit_2_without_a_traceback(args: list[str], message: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(args, capsys)
    assert code == 2 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_buffer_too_large_for_memory_is_one_rounded_line_and_leaves_no_folder(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "runs" / "x"
    code, _, err = run_cli(["train", "--set", "buffer_size=1000000000000", "--episodes", "1", "--out", str(run),
                            "--quiet"], capsys)
    one_line_error(code, err, 2, "buffer_size=1_000_000_000_000: a buffer of capacity 1000000000000")
    # Pendulum's 3 + 1 + 1 + 3 + 1 floats and a generation per slot, plus the sum tree: 62,824 GiB.
    assert re.search(r"needs 62,824 GiB, but only [0-9.,]+ (GiB|MiB) of memory is available$", err.strip()), err
    assert not (tmp_path / "runs").exists()
    # A sane size in the same folder is not refused as "already holds a run".
    code, out, err = run_cli(["train", "--episodes", "1", "--out", str(run), *TINY], capsys)
    assert code == 0 and f"results in {run}" in out, err


class _FailsAtTheFirstStep(gym.Env[object, object]):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed: int | None = None, options: dict[str, object] | None = None) -> tuple[object, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: object) -> tuple[object, float, bool, bool, dict]:
        raise RuntimeError("the plant is unplugged")


def test_a_run_that_fails_in_its_first_episode_removes_every_folder_it_made(tmp_path: Path) -> None:
    gym.register("FailsAtTheFirstStep-v0", entry_point=_FailsAtTheFirstStep, max_episode_steps=10)
    try:
        config = preset("default", env_id="FailsAtTheFirstStep-v0", episodes=1)
        with pytest.raises(RuntimeError, match="unplugged"):
            train(config, out=tmp_path / "made" / "by" / "this" / "call", progress=False)
        assert list(tmp_path.iterdir()) == []
        (tmp_path / "there").mkdir()
        with pytest.raises(RuntimeError, match="unplugged"):
            train(config, out=tmp_path / "there" / "run", progress=False)
        assert [path.name for path in tmp_path.iterdir()] == ["there"] and not any((tmp_path / "there").iterdir())
    finally:
        gym.registry.pop("FailsAtTheFirstStep-v0")


@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_files_and_folders_get_the_modes_the_umask_gives(tmp_path: Path, mask: int) -> None:
    old = os.umask(mask)
    try:
        run = train(preset("thesis", episodes=2, max_episode_steps=20, hidden_sizes=(8, 8), learning_starts=5,
                           checkpoint_every=1), out=tmp_path / "run", progress=False)
        buffer_file = tmp_path / "buffer.bin"
        from pe_ddpg import ReplayBuffer
        ReplayBuffer(10, 2, 1).save(buffer_file)
    finally:
        os.umask(old)
    paths = [run.run_dir, *run.run_dir.rglob("*"), buffer_file]
    assert len(paths) > 8  # config.json, episodes.csv, checkpoints/, two checkpoints of three files each
    for path in paths:
        expected = (0o777 if path.is_dir() else 0o666) & ~mask
        assert path.stat().st_mode & 0o777 == expected, f"{path}: {oct(path.stat().st_mode & 0o777)}"


def _corrupt(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-10])


def test_resume_and_evaluate_skip_a_corrupt_newest_checkpoint_with_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    code, _, _ = run_cli(["train", "--episodes", "3", "--out", str(run), *TINY], capsys)
    assert code == 0
    _corrupt(run / "checkpoints" / "episode-000003" / "agent.pt")
    code, out, err = run_cli(["evaluate", "--checkpoint", str(run), "--episodes", "1"], capsys)
    assert code == 0 and "mean return" in out
    assert re.fullmatch(r"pe-ddpg: skipped checkpoint episode-000003: agent\.pt is truncated or corrupt "
                        r"\((\d+) bytes, checksum differs; expected (\d+) bytes\); using episode-000002\n", err), err
    code, out, err = run_cli(["train", "--episodes", "4", "--out", str(run), "--resume", *TINY], capsys)
    assert code == 0 and "4 episodes" in out
    assert err.count("\n") == 1 and "skipped checkpoint episode-000003" in err and "using episode-000002" in err
    # Refused only when no checkpoint is intact, and then nothing changes.
    for checkpoint in (run / "checkpoints").iterdir():
        _corrupt(checkpoint / "buffer.bin")
    before = snapshot(run)
    code, _, err = run_cli(["train", "--episodes", "5", "--out", str(run), "--resume", *TINY], capsys)
    one_line_error(code, err, 2, "no intact checkpoint in")
    assert snapshot(run) == before


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A TINY run of three episodes (checkpoints after 2 and 3), made once: each test damages a copy."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    assert main(["train", "--episodes", "3", "--out", str(out), *TINY]) == 0
    return out


@pytest.mark.parametrize("case", DAMAGES, ids=str)
def test_a_damaged_checkpoint_is_skipped_at_the_command_line_in_one_line(
        tiny_run: Path, tmp_path: Path, case: Damage, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # where the crafted pickle would write the file it names
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    newest, older = run / "checkpoints" / "episode-000003", run / "checkpoints" / "episode-000002"
    case.damage(newest)
    before = tree_hash(run)
    skipped = re.compile(rf"pe-ddpg: skipped checkpoint episode-000003: [^\n]*{re.escape(case.message)}[^\n]*; "
                         r"using episode-000002\n")
    code, out, err = run_cli(["evaluate", "--checkpoint", str(run), "--episodes", "1"], capsys)
    assert code == 0 and "mean return" in out
    assert skipped.fullmatch(err) if case.agent else err == "", err
    code, out, err = run_cli(["export", str(run), "--format", "torchscript", "--out", str(tmp_path / "policy.pt")],
                             capsys)
    assert code == 0 and (tmp_path / "policy.pt").is_file()
    assert skipped.fullmatch(err) if case.agent else err == "", err
    assert tree_hash(run) == before
    # With every checkpoint damaged so, a resume (and an evaluation, where it sees the damage) is refused in one
    # line and changes nothing.
    case.damage(older)
    before = tree_hash(run)
    code, _, err = run_cli(["train", "--episodes", "4", "--out", str(run), "--resume", *TINY], capsys)
    one_line_error(code, err, 2, "no intact checkpoint in")
    assert case.message in err and "\x1b" not in err and "weights_only" not in err
    if case.agent:
        code, _, err = run_cli(["evaluate", "--checkpoint", str(run), "--episodes", "1"], capsys)
        one_line_error(code, err, 2, "no intact checkpoint in")
    assert tree_hash(run) == before
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("case", named("flipped bit in state.json", "agent.pt of another task",
                                       "buffer.bin of capacity 1e15"), ids=str)
def test_a_resume_at_the_command_line_goes_on_from_the_newest_intact_checkpoint(
        tiny_run: Path, tmp_path: Path, case: Damage, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    case.damage(run / "checkpoints" / "episode-000003")
    code, out, err = run_cli(["train", "--episodes", "4", "--out", str(run), "--resume", *TINY], capsys)
    assert code == 0 and "4 episodes" in out
    assert err.count("\n") == 1 and err.startswith("pe-ddpg: skipped checkpoint episode-000003: ")
    assert case.message in err and err.endswith("; using episode-000002\n")
    assert [row.split(",")[0] for row in (run / "episodes.csv").read_text().splitlines()[1:]] == ["1", "2", "3", "4"]


def test_a_resume_past_a_corrupt_checkpoint_keeps_intact_ones_in_rotation(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pe_ddpg import preset, train
    from pe_ddpg.checkpoint import read_checkpoint

    run = tmp_path / "run"
    assert run_cli(["train", "--episodes", "3", "--out", str(run), *TINY], capsys)[0] == 0
    _corrupt(run / "checkpoints" / "episode-000003" / "buffer.bin")
    # Resumed from episode 2, the run redoes episode 3 without a checkpoint there and writes one at 4. The corrupt
    # checkpoint of the abandoned episode 3 must not count as one of the two kept, or episode 2's would go.
    code, _, err = run_cli(["train", "--episodes", "4", "--out", str(run), "--resume", *TINY,
                            "--set", "checkpoint_every=2"], capsys)
    assert code == 0 and "using episode-000002" in err
    kept = sorted(path.name for path in (run / "checkpoints").iterdir())
    assert kept == ["episode-000002", "episode-000004"]  # the set-aside one went with the checkpoint after it
    assert [read_checkpoint(run / "checkpoints" / name).episodes_done for name in kept] == [2, 4]

    # Until a checkpoint at or after its episode exists, the corrupt one is kept aside, out of the rotation.
    _corrupt(run / "checkpoints" / "episode-000004" / "agent.pt")

    def interrupt_after_one(record: dict[str, float]) -> None:
        raise KeyboardInterrupt  # the run ends with a checkpoint of episode 3, before the corrupt one's episode

    config = preset("thesis", episodes=6, max_episode_steps=20, hidden_sizes=(8, 8), learning_starts=5)
    with pytest.raises(KeyboardInterrupt):
        train(config, out=run, resume=True, progress=False, on_episode=interrupt_after_one)
    assert sorted(path.name for path in (run / "checkpoints").iterdir()) == \
        ["episode-000002", "episode-000003", "skipped-episode-000004"]
    assert read_checkpoint(run / "checkpoints" / "episode-000002").episodes_done == 2


@pytest.mark.parametrize("damage", ["garbage,,,", "1,2", "1,2,3,4,5,6,7,8,9,10,11"])
def test_a_damaged_episodes_csv_is_one_line_naming_the_line_and_changes_nothing(
        damage: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    assert run_cli(["train", "--episodes", "2", "--out", str(run), *TINY], capsys)[0] == 0
    lines = (run / "episodes.csv").read_text().splitlines()
    (run / "episodes.csv").write_text("\n".join([lines[0], damage, *lines[2:]]) + "\n")
    before = snapshot(run)
    code, _, err = run_cli(["train", "--episodes", "3", "--out", str(run), "--resume", *TINY], capsys)
    one_line_error(code, err, 2, "episodes.csv, line 2: not a row of 10 numbers")
    assert snapshot(run) == before


def test_a_torn_last_line_after_the_checkpoint_is_cut_and_the_run_resumes(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    assert run_cli(["train", "--episodes", "2", "--out", str(run), *TINY], capsys)[0] == 0
    with (run / "episodes.csv").open("a") as handle:
        handle.write("3,-12")  # what a crash halfway through writing episode 3's row leaves
    code, out, _ = run_cli(["train", "--episodes", "3", "--out", str(run), "--resume", *TINY], capsys)
    assert code == 0 and "3 episodes" in out
    assert [row.split(",")[0] for row in (run / "episodes.csv").read_text().splitlines()[1:]] == ["1", "2", "3"]


def test_a_refused_resume_changes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    assert run_cli(["train", "--algo", "ddpg", "--episodes", "2", "--out", str(run), *TINY], capsys)[0] == 0
    before = snapshot(run)
    code, _, err = run_cli(["train", "--algo", "pe-ddpg", "--episodes", "3", "--out", str(run), "--resume", *TINY],
                           capsys)
    one_line_error(code, err, 2, "algo='ddpg' (this run: 'pe-ddpg')")
    code, _, err = run_cli(["train", "--algo", "ddpg", "--episodes", "3", "--out", str(run), *TINY], capsys)
    one_line_error(code, err, 2, "already holds a run: resume it")
    assert snapshot(run) == before


def test_resuming_when_episodes_csv_lost_rows_says_what_was_found_and_expected(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    assert run_cli(["train", "--episodes", "2", "--out", str(run), *TINY], capsys)[0] == 0
    lines = (run / "episodes.csv").read_text().splitlines()
    (run / "episodes.csv").write_text(lines[0] + "\n")
    before = snapshot(run)
    code, _, err = run_cli(["train", "--episodes", "3", "--out", str(run), "--resume", *TINY], capsys)
    one_line_error(code, err, 2, "its newest intact checkpoint was written after episode 2, "
                                 "but episodes.csv records only 0 episode(s)")
    assert snapshot(run) == before


def test_out_that_is_a_file_or_lies_under_one_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    afile = tmp_path / "afile"
    afile.write_text("mine")
    code, _, err = run_cli(["train", "--episodes", "1", "--out", str(afile), *TINY], capsys)
    one_line_error(code, err, 2, f"--out {afile} is a file, not a folder")
    code, _, err = run_cli(["train", "--episodes", "1", "--out", str(afile / "run"), *TINY], capsys)
    one_line_error(code, err, 2, f"--out {afile / 'run'} lies under {afile}, which is a file, not a folder")
    code, _, err = run_cli(["reproduce", "--out", str(afile / "study"), "--seeds", "1", "--episodes", "1",
                            "--workers", "1", "--quiet", "--set", "max_episode_steps=5"], capsys)
    one_line_error(code, err, 2, "which is a file, not a folder")
    code, _, err = run_cli(["sweep", "--out", str(afile), "--param", "tau", "--values", "0.1", "--seeds", "1"],
                           capsys)
    one_line_error(code, err, 2, f"--out {afile} is a file, not a folder")
    assert afile.read_text() == "mine" and [p.name for p in tmp_path.iterdir()] == ["afile"]


def test_an_out_folder_the_system_refuses_is_one_line_with_exit_1(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    too_long = tmp_path / ("x" * 300) / "run"
    code, _, err = run_cli(["train", "--episodes", "1", "--out", str(too_long), *TINY], capsys)
    one_line_error(code, err, 1, "File name too long")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("args", "message"), [
    (["evaluate", "--checkpoint", "{run}", "--episodes", "0"], "--episodes must be positive, got 0"),
    (["evaluate", "--checkpoint", "{run}", "--seed", "-3"], "--seed must be >= 0, got -3"),
    (["evaluate", "--checkpoint", "{run}/config.json"], "neither a checkpoint nor a run folder"),
    (["evaluate", "--checkpoint", "{run}/checkpoints/episode-000001/agent.pt"], "neither a checkpoint"),
    (["reproduce", "--out", "{tmp}/s", "--seeds", "0"], "--seeds must be positive, got 0"),
    (["reproduce", "--out", "{tmp}/s", "--workers", "0"], "--workers must be positive, got 0"),
    (["reproduce", "--out", "{tmp}/s", "--episodes", "0"], "episodes must be positive"),
    (["reproduce", "--out", "{tmp}/s", "--algos", "ddpg,sac"], "--algos: unknown algorithm(s) sac"),
    (["reproduce", "--out", "{tmp}/s", "--algos", ","], "--algos needs at least one value"),
    (["reproduce", "--out", "{tmp}/s", "--set", "gamma=2"], "gamma must be in [0.0, 1.0]"),
    (["sweep", "--out", "{tmp}/s", "--param", "size", "--values", "1"], "--param: unknown setting 'size'"),
    (["sweep", "--out", "{tmp}/s", "--param", "batch_size", "--values", "32,big"], "--values batch_size: cannot "
                                                                                    "read 'big' as int"),
    (["sweep", "--out", "{tmp}/s", "--param", "batch_size", "--values", ""], "--values needs at least one value"),
    (["sweep", "--out", "{tmp}/s", "--param", "batch_size", "--values", "0"], "batch_size must be positive"),
    (["sweep", "--out", "{tmp}/s", "--param", "seed", "--values", "1,2"], "--param seed: every value already runs"),
    (["reproduce", "--out", "{run}", "--seeds", "1"], "holds a training run (episodes.csv), not a study"),
    (["study", "--out", "{run}", "--tasks", "Pendulum-v1"], "holds a training run (episodes.csv), not a study"),
    (["sweep", "--out", "{tmp}/s", "--param", "buffer-size", "--values", "10"], "batch_size (64) is larger than "
                                                                                "buffer_size (10)"),
    # --set may not change what the command sets itself: it would be overridden without a word
    (["reproduce", "--out", "{tmp}/s", "--set", "episodes=10"], "--set episodes: reproduce sets episodes from "
                                                                "--episodes; use that"),
    (["reproduce", "--out", "{tmp}/s", "--set", "algo=td3"], "--set algo: reproduce sets algo from --algos"),
    (["sweep", "--out", "{tmp}/s", "--param", "batch_size", "--values", "32", "--set", "batch_size=64"],
     "--set batch_size: sweep sets batch_size from --values"),
    (["sweep", "--out", "{tmp}/s", "--param", "batch_size", "--values", "32", "--set", "algo=ddpg"],
     "--set algo: sweep sets algo from its algorithm (PE-DDPG)"),
    (["study", "--out", "{tmp}/s", "--tasks", "Pendulum-v1", "--set", "steps=5000"],
     "--set steps: study sets steps from --steps"),
    (["study", "--out", "{tmp}/s", "--tasks", "Pendulum-v1", "--set", "prioritization=rank"],
     "--set prioritization: study sets prioritization from --prioritizations"),
    (["study", "--out", "{tmp}/s", "--tasks", "Pendulum-v1", "--set", "seed=3"], "--set seed: study sets seed from "
                                                                                 "--seeds"),
    (["study", "--out", "{tmp}/s", "--tasks", "Pendulum-v1", "--algos", "td3", "--prioritizations", "rank"],
     "--prioritizations: only for the pe- algorithms, and --algos names none"),
    (["study", "--out", "{tmp}/s", "--tasks", "Pendulum-v1", "--report-only", "--ray-address", "auto"],
     "--ray-address: --report-only starts no run"),
    (["train", "--resume", "--episodes", "1"], "--resume needs --out, the run folder to continue"),
])
def test_every_other_command_refuses_bad_input_in_one_line_and_changes_nothing(
        args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    assert run_cli(["train", "--episodes", "1", "--out", str(run), *TINY], capsys)[0] == 0
    before = snapshot(tmp_path)
    code, _, err = run_cli([arg.format(run=run, tmp=tmp_path) for arg in args], capsys)
    one_line_error(code, err, 2, message)
    assert snapshot(tmp_path) == before


def test_list_settings_shows_the_values_of_the_preset_and_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["train", "--list-settings", "--preset", "thesis", "--set", "tau=0.5"], capsys)
    assert code == 0 and "\ntau = 0.5\n" in out and "\nbatch_size = 64\n" in out  # the defaults: 0.005, 256
    assert out.count("\n    ") == len(Config.field_docs())  # each with its description


def test_progress_in_a_log_is_a_plain_line_every_10_episodes_and_30_seconds(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    args = ["train", "--episodes", "12", *[a for a in TINY if a != "--quiet"], "--set", "max_episode_steps=5"]
    monkeypatch.setattr(RunProgress, "SECONDS_BETWEEN_LINES", 0.0)
    code, _, err = run_cli([*args, "--out", str(tmp_path / "a")], capsys)
    lines = err.splitlines()
    assert code == 0 and len(lines) == 2 and "\r" not in err, err
    assert re.fullmatch(r"episode 10/12 return -?[0-9.]+ mean of last 10 -?[0-9.]+ [0-9]+ steps/s", lines[0])
    assert lines[1].startswith("episode 12/12 ")
    # Ten episodes are not enough while 30 seconds have not passed: only the closing line.
    monkeypatch.setattr(RunProgress, "SECONDS_BETWEEN_LINES", 3600.0)
    code, _, err = run_cli([*args, "--out", str(tmp_path / "b")], capsys)
    assert code == 0 and err.splitlines() == [err.splitlines()[0]] and err.startswith("episode 12/12 ")
    code, _, err = run_cli([*args, "--out", str(tmp_path / "c"), "--quiet"], capsys)
    assert code == 0 and err == ""


@pytest.mark.slow
def test_a_study_in_a_log_reports_finished_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["reproduce", "--out", str(tmp_path / "s"), "--seeds", "1", "--episodes", "2",
                              "--workers", "1", "--set", "max_episode_steps=5", "--set", "hidden_sizes=8,8",
                              "--set", "learning_starts=2"], capsys)
    assert code == 0, err
    lines = err.splitlines()
    assert lines[0] == "runs 0/2  episodes 0/4  elapsed 0m00s  left ~?"
    assert sorted(line.split(":")[0] for line in lines[1:]) == ["finished ddpg-seed00", "finished pe-ddpg-seed00"]


@pytest.mark.slow
def test_a_study_on_a_step_budget_counts_steps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["study", "--out", str(tmp_path / "s"), "--tasks", "Pendulum-v1", "--preset", "default",
                            "--steps", "60", "--seeds", "1", "--workers", "1", "--set", "max_episode_steps=20",
                            "--set", "hidden_sizes=8,8", "--set", "learning_starts=10"], capsys)
    assert code == 0, err
    lines = err.splitlines()
    assert lines[0] == "runs 0/2  steps 0/120  elapsed 0m00s  left ~?"
    assert lines[-1].split(": ")[1].startswith("runs 2/2  steps 120/120  ")


@pytest.mark.skipif(sys.platform == "win32", reason="Windows has no SIGINT to send to another process")
def test_ctrl_c_exits_130_in_one_line_and_the_run_resumes(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    command = [sys.executable, "-m", "pe_ddpg", "train", "--episodes", "1000", "--out", str(run), *TINY]
    with child_process(command, stderr=subprocess.PIPE) as child:
        _wait_for_a_checkpoint(child, run)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=60)
    assert child.returncode == 130
    assert err == "pe-ddpg: interrupted (a run continues from its last checkpoint with --resume)\n"
    # The resume in this process: what it reads was written by the one that was stopped.
    code, out, err = run_cli(["train", "--episodes", "3", "--out", str(run), "--resume", *TINY], capsys)
    assert code == 0 and "3 episodes" in out, err


@pytest.mark.skipif(sys.platform == "win32", reason="a POSIX shell's trap sets the ignored SIGINT")
def test_a_run_started_with_sigint_ignored_keeps_ignoring_it_and_sigterm_still_ends_it(tmp_path: Path) -> None:
    # As a background job of a non-interactive shell (`pe-ddpg train &` in a script, nohup) starts: the Unix
    # convention is that such a job does not answer Ctrl-C, meant for the foreground; SIGTERM still stops it.
    run = tmp_path / "run"
    command = ["sh", "-c", 'trap "" INT; exec "$0" "$@"', sys.executable, "-m", "pe_ddpg", "train",
               "--episodes", "1000", "--out", str(run), *TINY]
    with child_process(command, stderr=subprocess.PIPE) as child:
        _wait_for_a_checkpoint(child, run)
        child.send_signal(signal.SIGINT)
        steps = steps_recorded(run)
        deadline = time.monotonic() + 60
        while steps_recorded(run) < steps + 40:  # two more episodes of 20 steps: it went on
            assert child.poll() is None, child.communicate()[1]
            assert time.monotonic() < deadline, "the run stopped learning after SIGINT"
            time.sleep(0.05)
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=60)
    assert child.returncode == 143
    assert err == "pe-ddpg: terminated (a run continues from its last checkpoint with --resume)\n"


def _wait_for_a_checkpoint(child: subprocess.Popen[str], run: Path) -> None:
    deadline = time.monotonic() + 120
    while latest_checkpoint(run / "checkpoints") is None:
        assert child.poll() is None and time.monotonic() < deadline, "the run never wrote a checkpoint"
        time.sleep(0.05)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the study's processes from /proc")
@pytest.mark.parametrize("whole_group", [False, True], ids=["the-study-alone", "every-process"])
@pytest.mark.slow
def test_sigterm_ends_a_studys_workers_too_and_its_runs_resume(tmp_path: Path, whole_group: bool) -> None:
    study = tmp_path / "study"
    # Pendulum's 200-step episodes, two seeds on two workers: both runs are under way when the signal comes.
    command = [sys.executable, "-m", "pe_ddpg", "study", "--out", str(study), "--tasks", "Pendulum-v1",
               "--algos", "ddpg", "--seeds", "2", "--workers", "2", "--steps", "2000", "--preset", "thesis",
               "--set", "hidden_sizes=8,8", "--set", "learning_starts=5", "--set", "checkpoint_every=1", "--quiet"]
    runs = [study / "runs" / f"Pendulum-v1__ddpg__seed{seed:02d}" for seed in range(2)]
    started: dict[int, str] = {}
    deadline = time.monotonic() + 180
    with child_process(command, stderr=subprocess.PIPE) as child:
        while not all(latest_checkpoint(run / "checkpoints") for run in runs):
            assert child.poll() is None and time.monotonic() < deadline, "the runs never wrote a checkpoint"
            started.update(descendants(child.pid))
            time.sleep(0.1)
        started.update(descendants(child.pid))
        if whole_group:
            # Every process at once, as pkill -f or a scheduler ending a job's process group does: the workers
            # and the manager serving their progress queue may be gone before the study's process reacts.
            os.killpg(child.pid, signal.SIGTERM)
        else:
            child.send_signal(signal.SIGTERM)  # the study's process alone, as kill or a process manager sends it
        # (Workers left running would keep the stderr pipe open: this would time out.)
        _, err = child.communicate(timeout=120)
        assert child.returncode == 143, err
        assert err == "pe-ddpg: terminated (a run continues from its last checkpoint with --resume)\n"
        spawned = [pid for pid, line in started.items() if "multiprocessing.spawn" in line]
        assert len(spawned) >= 3, started  # two workers and the manager serving their progress queue
        # multiprocessing's resource tracker ends on its own once the study's process has gone: a moment later.
        left = {pid: line for pid, line in started.items() if alive(pid)}
        gone_by = time.monotonic() + 30
        while left and time.monotonic() < gone_by:
            time.sleep(0.1)
            left = {pid: line for pid, line in left.items() if alive(pid)}
        assert left == {}
    assert all(0 < steps_recorded(run) < 2000 for run in runs)
    if not whole_group:
        return  # the same checkpoints either way: resuming from them is shown once, after the harder stop
    done = subprocess.run(command, capture_output=True, text=True, check=False, timeout=300)
    assert done.returncode == 0, done.stderr
    assert [steps_recorded(run) for run in runs] == [2000, 2000]


def test_config_error_is_a_value_error_for_library_users() -> None:
    with pytest.raises(ValueError, match="buffer_size=10_000_000_000_000"):
        train(preset("default", buffer_size=10**13, episodes=1), out=None, progress=False)
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(("changes", "message"), [
    ({"batch_size": 1.5}, "batch_size must be a whole number, got 1.5"),
    ({"seed": 0.5}, "seed must be a whole number, got 0.5"),
    ({"steps": 2.5}, "steps must be a whole number or None, got 2.5"),
    ({"alpha": "0.6"}, "alpha must be a number, got '0.6'"),
    ({"tensorboard": 1}, "tensorboard must be true or false, got 1"),
    ({"hidden_sizes": (64.0, 64)}, "hidden_sizes must be a tuple of whole numbers, got (64.0, 64)"),
    ({"env_id": 3}, "env_id must be a string, got 3"),
    ({"n_step": True}, "n_step must be a whole number, got True"),
])
def test_settings_of_the_wrong_type_are_refused_from_python_too(changes: dict[str, object], message: str) -> None:
    # The command line parses each setting into its type; Python callers get the same check.
    with pytest.raises(ConfigError, match=re.escape(message)):
        Config(**changes)  # type: ignore[arg-type]
    made = Config(alpha=1, seed=np.int64(3), hidden_sizes=[64, 64])  # numpy's integers are whole numbers
    assert (made.alpha, made.seed, made.hidden_sizes) == (1.0, 3, (64, 64)) and type(made.seed) is int
