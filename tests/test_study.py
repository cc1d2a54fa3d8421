"""Studies: finished runs are skipped, interrupted ones continue; reproduce and sweep write every file."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
from pathlib import Path

import pytest
from pe_ddpg import Config, ConfigError, preset, train
from pe_ddpg.cli import main
from pe_ddpg.study import RunSpec, StudyError, is_finished, run_path, run_study, steps_recorded

TINY = {"episodes": 3, "max_episode_steps": 30, "hidden_sizes": (8, 8), "learning_starts": 10,
        "checkpoint_every": 1}
TINY_SETTINGS = ["--set", "max_episode_steps=30", "--set", "hidden_sizes=8,8", "--set", "learning_starts=10",
                 "--set", "checkpoint_every=1"]


def rows(path: Path) -> list[dict[str, str]]:
    with (path / "episodes.csv").open() as handle:
        return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(handle)]


@pytest.mark.slow
def test_finished_runs_are_skipped_and_interrupted_ones_continue(tmp_path: Path) -> None:
    finished = RunSpec("finished", preset("thesis", seed=1, **TINY))
    interrupted = RunSpec("interrupted", preset("thesis", seed=2, **TINY))
    train(finished.config, out=run_path(tmp_path, "finished"), progress=False)
    train(interrupted.config, out=run_path(tmp_path, "interrupted"), progress=False, stop_after=1)
    before = (run_path(tmp_path, "finished") / "episodes.csv").stat().st_mtime_ns
    assert is_finished(run_path(tmp_path, "finished"), finished.config)
    assert not is_finished(run_path(tmp_path, "interrupted"), interrupted.config)

    run_study([finished, interrupted], tmp_path, workers=2, progress=False)
    assert (run_path(tmp_path, "finished") / "episodes.csv").stat().st_mtime_ns == before
    assert is_finished(run_path(tmp_path, "interrupted"), interrupted.config)
    train(interrupted.config, out=tmp_path / "uninterrupted", progress=False)
    assert rows(run_path(tmp_path, "interrupted")) == rows(tmp_path / "uninterrupted")


@pytest.mark.slow
def test_a_tiny_reproduce_writes_every_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "study"
    args = ["reproduce", "--out", str(out), "--seeds", "2", "--episodes", "3", "--workers", "2", "--quiet",
            *TINY_SETTINGS]
    assert main(args) == 0
    for name in ("tables.md", "summary.json", "fig_5_2_return.png", "fig_5_3_td_error.png"):
        assert (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "ddpg-seed00", "ddpg-seed01", "pe-ddpg-seed00", "pe-ddpg-seed01"]
    assert all(len(rows(p)) == 3 for p in (out / "runs").iterdir())
    first = {p.name: rows(p) for p in (out / "runs").iterdir()}
    # Run again: nothing is recomputed, and the report is rebuilt from the same runs.
    assert main(args) == 0
    assert {p.name: rows(p) for p in (out / "runs").iterdir()} == first
    assert "tables in" in capsys.readouterr().out


@pytest.mark.slow
def test_a_tiny_sweep_writes_its_figure(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "--out", str(out), "--param", "batch_size", "--values", "4,8", "--seeds", "1",
                 "--episodes", "3", "--workers", "2", "--quiet", *TINY_SETTINGS]) == 0
    assert (out / "fig_sweep_batch_size.png").stat().st_size > 0
    assert (out / "sweep.md").exists() and (out / "sweep.json").exists()
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["batch_size=4-seed00", "batch_size=8-seed00"]


@pytest.mark.parametrize(("args", "message"), [
    (["reproduce", "--seeds", "0"], "--seeds must be positive"),
    (["reproduce", "--workers", "0"], "--workers must be positive"),
    (["reproduce", "--algos", "ddpg,td3"], "unknown algorithm(s) td3"),
    (["sweep", "--param", "nope", "--values", "1"], "--param: unknown setting 'nope'"),
])
def test_bad_study_arguments_are_one_line(args: list[str], message: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_a_ddpg_run_computes_the_same_whatever_the_prioritization_settings(tmp_path: Path) -> None:
    base = preset("thesis", algo="ddpg", seed=3, **TINY)
    other = base.replace(weight_normalization="batch", alpha=0.9, priority_eps=1e-3, checkpoint_every=2)
    assert base.computes_the_same_as(other) and other.computes_the_same_as(base)
    train(base, out=tmp_path / "a", progress=False)
    train(other, out=tmp_path / "b", progress=False)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    # PE-DDPG reads them: the same change is a different run, and its episodes differ.
    prioritized = base.replace(algo="pe-ddpg")
    assert not prioritized.computes_the_same_as(prioritized.replace(weight_normalization="batch"))
    train(prioritized, out=tmp_path / "c", progress=False)
    train(prioritized.replace(weight_normalization="batch"), out=tmp_path / "d", progress=False)
    assert rows(tmp_path / "c") != rows(tmp_path / "d")
    assert not base.computes_the_same_as(base.replace(tau=1e-3))


def test_a_single_process_run_computes_the_same_whatever_the_distributed_settings() -> None:
    # Runs written before learner_prefetch's default changed must still count as finished.
    base = preset("default", seed=1)
    assert base.computes_the_same_as(base.replace(learner_prefetch=4, chunk_size=10, remote_timeout=5.0))
    distributed = base.replace(actors=2)
    assert not distributed.computes_the_same_as(distributed.replace(chunk_size=10))
    assert not base.computes_the_same_as(distributed)


def test_finished_means_every_episode_recorded_with_the_same_settings(tmp_path: Path) -> None:
    import shutil

    spec = RunSpec("run", preset("thesis", **TINY))
    train(spec.config, out=run_path(tmp_path, "run"), progress=False)
    shutil.rmtree(run_path(tmp_path, "run") / "checkpoints")  # as in a fresh clone of results/
    assert is_finished(run_path(tmp_path, "run"), spec.config)
    assert not is_finished(run_path(tmp_path, "run"), spec.config.replace(tau=0.5))
    assert not is_finished(run_path(tmp_path, "run"), spec.config.replace(episodes=4))
    assert not is_finished(tmp_path / "nothing", spec.config)


@pytest.mark.slow
def test_reproduce_reuse_links_only_runs_that_compute_the_same(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    common = ["--seeds", "1", "--episodes", "3", "--workers", "1", *TINY_SETTINGS]
    assert main(["reproduce", "--out", str(tmp_path / "first"), "--quiet", *common]) == 0
    before = {p.name: rows(p) for p in (tmp_path / "first" / "runs").iterdir()}
    assert main(["reproduce", "--out", str(tmp_path / "second"), "--reuse", str(tmp_path / "first"),
                 "--set", "weight_normalization=batch", *common]) == 0
    assert "reused 1 finished run(s)" in capsys.readouterr().out
    runs = tmp_path / "second" / "runs"
    assert (runs / "ddpg-seed00").is_symlink() and not (runs / "pe-ddpg-seed00").is_symlink()
    assert os.readlink(runs / "ddpg-seed00") == os.path.join("..", "..", "first", "runs", "ddpg-seed00")
    assert rows(runs / "ddpg-seed00") == before["ddpg-seed00"]
    assert rows(runs / "pe-ddpg-seed00") != before["pe-ddpg-seed00"]
    assert {p.name: rows(p) for p in (tmp_path / "first" / "runs").iterdir()} == before
    # A longer budget would continue the linked run inside the first study: refused.
    longer = [*common[:common.index("--episodes")], "--episodes", "4", *common[common.index("--episodes") + 2:]]
    with pytest.raises(SystemExit):
        main(["reproduce", "--out", str(tmp_path / "second"), "--set", "weight_normalization=batch", *longer])
    assert "ddpg-seed00 links to another study's run, which this one would change" in capsys.readouterr().err
    assert {p.name: rows(p) for p in (tmp_path / "first" / "runs").iterdir()} == before
    with pytest.raises(SystemExit):
        main(["reproduce", "--out", str(tmp_path / "third"), "--reuse", str(tmp_path / "none"), *common])
    assert "--reuse" in capsys.readouterr().err and not (tmp_path / "third").exists()


@pytest.mark.slow
def test_a_study_refuses_runs_of_other_settings_in_its_folder_and_changes_nothing(tmp_path: Path) -> None:
    import shutil

    spec = RunSpec("run", preset("thesis", **TINY))
    train(spec.config, out=run_path(tmp_path, "run"), progress=False, stop_after=2)
    shutil.rmtree(run_path(tmp_path, "run") / "checkpoints")  # a committed run carries none
    before = rows(run_path(tmp_path, "run"))
    for changed, made in ((spec.config.replace(tau=0.5), "tau=0.0001 (this run: 0.5)"),
                          (spec.config.replace(episodes=4), "episodes=3 (this run: 4)")):
        with pytest.raises(ConfigError, match=rf"holds a run made with {re.escape(made)} and no checkpoint to go on "
                                              r"from; choose another --out"):
            run_study([RunSpec("run", changed), RunSpec("other", changed.replace(seed=5))], tmp_path, workers=1,
                      progress=False)
        assert rows(run_path(tmp_path, "run")) == before and not run_path(tmp_path, "other").exists()
    (run_path(tmp_path, "run") / "config.json").write_text("{")  # damaged: whose run it is cannot be told
    with pytest.raises(ConfigError, match=r"its config\.json cannot be read"):
        run_study([spec], tmp_path, workers=1, progress=False)
    assert rows(run_path(tmp_path, "run")) == before
    (run_path(tmp_path, "run") / "config.json").write_text(json.dumps(spec.config.to_dict()))
    # The same settings continue it (from the start: it has no checkpoint).
    run_study([spec], tmp_path, workers=1, progress=False)
    assert is_finished(run_path(tmp_path, "run"), spec.config) and rows(run_path(tmp_path, "run"))[:2] == before
    # With its checkpoints, a longer budget continues it.
    longer = RunSpec("run", spec.config.replace(episodes=4))
    run_study([longer], tmp_path, workers=1, progress=False)
    assert is_finished(run_path(tmp_path, "run"), longer.config) and rows(run_path(tmp_path, "run"))[:2] == before
    with pytest.raises(ConfigError, match="the run is 4 episodes in, past this run's budget of 2 episodes"):
        run_study([RunSpec("run", spec.config.replace(episodes=2))], tmp_path, workers=1, progress=False)


def test_a_study_interrupted_while_its_manager_starts_leaves_no_process(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import multiprocessing
    from multiprocessing.connection import Connection

    def interrupted(self: Connection) -> object:
        # The first read is the manager's address, sent by its process once started: Ctrl-C or SIGTERM comes
        # while the study waits for it, before the manager is set to be stopped at exit.
        monkeypatch.undo()
        raise KeyboardInterrupt

    monkeypatch.setattr(Connection, "recv", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_study([RunSpec("run", preset("thesis", **TINY))], tmp_path, workers=1, progress=False)
    assert multiprocessing.active_children() == []


@pytest.mark.slow
def test_a_killed_worker_is_reported_as_that_and_the_other_runs_go_on(tmp_path: Path) -> None:
    def on(env_id: str, seed: int) -> Config:
        return preset("default", **{**TINY, "env_id": f"toy_envs:PeDdpgTest/{env_id}", "seed": seed})

    # One worker takes the runs in order; the second's environment kills its process (as the out-of-memory killer
    # would) during its first episode, and the pool ends the third with the same exception.
    specs = [RunSpec("first", on("Target-v0", 0)), RunSpec("killed", on("Killed-v0", 0)),
             RunSpec("queued", on("Target-v0", 1))]
    with pytest.raises(StudyError) as failure:
        run_study(specs, tmp_path, workers=1, progress=False)
    abruptly = "not finished: a worker process of the study ended abruptly (killed, out of memory?)"
    assert str(failure.value).splitlines() == [
        "2 run(s) did not finish:", f"killed: {abruptly}; run the study again to resume it",
        f"queued: {abruptly}; run the study again to resume it"]
    assert is_finished(run_path(tmp_path, "first"), specs[0].config)


def test_a_study_refuses_two_runs_of_one_name(tmp_path: Path) -> None:
    spec = RunSpec("Pendulum-v1__td3__seed00", preset("thesis", **TINY))
    with pytest.raises(ConfigError, match="two runs named Pendulum-v1__td3__seed00"):
        run_study([spec, spec], tmp_path, workers=1, progress=False)
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_an_interrupted_study_starts_no_queued_run_and_leaves_no_worker(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import multiprocessing

    from pe_ddpg.progress import StudyProgress

    def interrupt(self: StudyProgress, name: str) -> None:
        raise KeyboardInterrupt  # as Ctrl-C in the study's process, when the first run has finished

    monkeypatch.setattr(StudyProgress, "finished_run", interrupt)
    specs = [RunSpec(f"run{seed}", preset("thesis", seed=seed, **{**TINY, "episodes": 30})) for seed in range(4)]
    with pytest.raises(KeyboardInterrupt):
        run_study(specs, tmp_path, workers=1, progress=False)
    assert multiprocessing.active_children() == []
    started = sorted(path.name for path in (tmp_path / "runs").iterdir())
    assert started[0] == "run0" and len(started) <= 2  # the first, and at most the one its worker took up next
    assert is_finished(run_path(tmp_path, "run0"), specs[0].config)


BEYOND = Path(__file__).resolve().parent.parent / "results" / "beyond"


@pytest.mark.skipif(not (BEYOND / "runs").is_dir(), reason="needs the repository's results/beyond")
@pytest.mark.slow
def test_the_committed_study_runs_are_still_recognized_as_finished(tmp_path: Path) -> None:
    # A new setting, or a changed default, must leave every committed run of tools/beyond.sh's study finished:
    # otherwise resuming the study would refuse it, or (before resume_refusal) redo it over the committed files.
    committed = [run for run in sorted((BEYOND / "runs").iterdir())
                 if (run / "config.json").exists() and steps_recorded(run) >= 100_000]
    assert committed
    shutil.copytree(BEYOND / "runs", tmp_path / "runs",
                    ignore=shutil.ignore_patterns("checkpoints", ".lock", "tensorboard"))
    code = main(["study", "--out", str(tmp_path), "--preset", "mujoco",
                 "--tasks", "InvertedDoublePendulum-v5,Hopper-v5,HalfCheetah-v5", "--algos", "td3,pe-td3",
                 "--prioritizations", "proportional,rank,lap,pal", "--seeds", "5", "--steps", "100000",
                 "--report-only"])
    assert code == 0
    report = json.loads((tmp_path / "comparison.json").read_text())
    scored = {f"{task}__{variant}__seed{seed:02d}" for task, by_variant in report["per_task"].items()
              for variant, entry in by_variant.items() for seed in entry["seeds"]}
    assert {run.name for run in committed} <= scored
    assert not {run.name for run in committed} & set(report["missing_runs"])
