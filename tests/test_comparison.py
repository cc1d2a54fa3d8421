"""The across-task comparison: run scores, IQM and stratified intervals in closed form; a tiny study end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from pe_ddpg import preset
from pe_ddpg.cli import main
from pe_ddpg.comparison import (
    interquartile_mean,
    probability_of_improvement,
    score_run,
    stratified_interval,
    write_comparison_report,
)
from pe_ddpg.run_folder import EPISODE_COLUMNS
from pe_ddpg.study import comparison_specs, variant_of
from scipy import stats


def write_run(folder: Path, lengths: list[int], returns: list[float]) -> Path:
    folder.mkdir(parents=True)
    with (folder / "episodes.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(EPISODE_COLUMNS)
        total = 0
        for i, (length, ret) in enumerate(zip(lengths, returns, strict=True), start=1):
            total += length
            writer.writerow([i, ret, length, total, 0.1, 1.0, 1.0, 0.1, 0.2, 1.0])
    return folder


def test_a_run_is_scored_by_its_last_tenth_and_its_step_weighted_mean(tmp_path: Path) -> None:
    # Episodes end at steps 100, 400, 900, 930, 960 of a 1000-step budget, and the budget cuts the last at 1000.
    run = write_run(tmp_path / "run", [100, 300, 500, 30, 30, 40], [-10.0, 0.0, 20.0, 30.0, 50.0, 5.0])
    scores = score_run(run, 1000)
    assert scores.final_return == pytest.approx((30.0 + 50.0) / 2)  # the whole episodes ending after step 900
    assert scores.auc == pytest.approx((100 * -10 + 300 * 0 + 500 * 20 + 30 * 30 + 30 * 50) / 960)
    # The curve holds the latest whole episode at every 20th step: none before step 100.
    assert np.isnan(scores.curve[:4]).all() and scores.curve[4] == -10.0 and scores.curve[-1] == 50.0
    assert scores.curve[44] == 20.0  # step 900: the third episode has just ended
    # A run the budget cut in its only episode is scored by that episode.
    alone = score_run(write_run(tmp_path / "alone", [1000], [7.0]), 1000)
    assert alone.final_return == alone.auc == 7.0


def test_runs_with_evaluations_are_scored_by_their_last_one_too(tmp_path: Path) -> None:
    runs: dict[str, dict[str, dict[int, Path]]] = {"task": {}}
    for variant, level in (("worse", -100.0), ("better", -10.0)):
        runs["task"][variant] = {}
        for seed in range(2):
            run = write_run(tmp_path / f"{variant}-{seed}", [50, 50], [-500.0, -400.0])  # alike in training
            (run / "evaluations.csv").write_text("episode,total_steps,mean_return,std_return,min_return,max_return\n"
                                                 f"1,50,-900.0,0,0,0\n2,100,{level + seed},0,0,0\n")
            runs["task"][variant][seed] = run
    assert score_run(runs["task"]["better"][1], 100).evaluation_return == -9.0
    summary = write_comparison_report(tmp_path, runs, 100, command="pe-ddpg study ...")
    assert summary["metrics"] == ["final_return", "auc", "evaluation_return"]
    assert summary["per_task"]["task"]["better"]["evaluation_return"]["value"] == pytest.approx(-9.5)
    assert summary["against_baseline"]["evaluation_return"]["better"]["task"]["value"] == pytest.approx(90.0)
    text = (tmp_path / "comparison.md").read_text()
    assert "## Evaluation return (the last evaluation's mean" in text and "## Against worse: evaluation return" in text
    # One run without evaluations: the report keeps to the training scores.
    (runs["task"]["worse"][0] / "evaluations.csv").unlink()
    assert np.isnan(score_run(runs["task"]["worse"][0], 100).evaluation_return)
    assert write_comparison_report(tmp_path, runs, 100, command="...")["metrics"] == ["final_return", "auc"]


def test_the_interquartile_mean_is_scipys_trimmed_mean() -> None:
    rng = np.random.default_rng(3)
    for shape in [(5, 3), (4, 1), (10, 4), (3, 2)]:
        scores = rng.normal(size=shape)
        assert float(interquartile_mean(scores)) == pytest.approx(stats.trim_mean(scores, 0.25, axis=None))
    batch = rng.normal(size=(7, 5, 3))
    np.testing.assert_allclose(interquartile_mean(batch), [stats.trim_mean(b, 0.25, axis=None) for b in batch])


def test_the_stratified_interval_resamples_seeds_within_each_task() -> None:
    rng = np.random.default_rng(0)
    # Seeds differ, tasks do not: the interval reflects the seed spread only.
    same = np.tile(np.array([[0.0], [1.0], [2.0], [3.0]]), (1, 3))
    low, high = stratified_interval(same, lambda x: np.asarray(x.mean(axis=(-2, -1))), rng)
    assert 0.0 < low < 1.5 < high < 3.0
    # Tasks differ, seeds do not: resampling within tasks never mixes them, so there is no spread at all.
    fixed = np.tile(np.array([[0.0, 10.0, 20.0]]), (4, 1))
    assert stratified_interval(fixed, lambda x: np.asarray(x.mean(axis=(-2, -1))), rng) == pytest.approx((10, 10))


def test_the_report_normalizes_per_task_and_ranks_the_variants(tmp_path: Path) -> None:
    runs: dict[str, dict[str, dict[int, Path]]] = {}
    for task, scale in (("easy", 1.0), ("hard", 1000.0)):
        for variant, level in (("worse", 0.0), ("better", 1.0)):
            runs.setdefault(task, {})[variant] = {
                seed: write_run(tmp_path / f"{task}-{variant}-{seed}", [50, 50], [scale * level + seed] * 2)
                for seed in range(3)}
    summary = write_comparison_report(tmp_path, runs, 100, command="pe-ddpg study ...", title="Two variants")
    easy = summary["per_task"]["easy"]
    assert easy["better"]["final_return"]["value"] == pytest.approx(2.0)  # 1 + mean of seeds 0, 1, 2
    iqm = summary["across_tasks"]["final_return"]
    # Per task, min-max over all six runs: "hard" puts worse at 0..2/1002 and better near 1.
    assert iqm["better"]["iqm"] > 0.5 > iqm["worse"]["iqm"]
    assert iqm["worse"]["ci95"][1] < iqm["better"]["ci95"][0]
    text = (tmp_path / "comparison.md").read_text()
    assert text.startswith("# Two variants\n\nCommand: `pe-ddpg study ...`")
    assert "| better |" in text and "IQM of normalized scores" in text
    assert json.loads((tmp_path / "comparison.json").read_text())["budget_steps"] == 100
    assert (tmp_path / "fig_easy.png").stat().st_size > 0 and (tmp_path / "fig_hard.png").stat().st_size > 0
    # Against the first variant ("worse"): on "easy", better - worse = 1 on every seed; on "hard", 1000.
    versus = summary["against_baseline"]["final_return"]["better"]
    assert summary["baseline"] == "worse"
    assert versus["easy"]["value"] == pytest.approx(1.0) and versus["easy"]["ci95"] == pytest.approx([1.0, 1.0])
    assert versus["hard"]["value"] == pytest.approx(1000.0)
    # Seeds 0..2 give returns level+0..2: on "easy" better (1, 2, 3) beats worse (0, 1, 2) in 6 of 9 pairs and
    # ties in 2 (P = 7/9); on "hard" always (P = 1); averaged over the two tasks, 8/9.
    assert versus["probability_of_improvement"]["value"] == pytest.approx((7 / 9 + 1.0) / 2)
    low, high = versus["probability_of_improvement"]["ci95"]
    assert 0.5 < low <= 8 / 9 <= high <= 1.0
    assert "## Against worse: final return" in text and "| better | +1.0 [+1.0, +1.0] | +1000.0" in text


def test_a_partial_report_shows_no_interval_for_one_seed_and_the_seeds_it_scores_across_tasks(
        tmp_path: Path) -> None:
    def runs_of(variant: str, task: str, seeds: range) -> dict[int, Path]:
        return {seed: write_run(tmp_path / f"{task}-{variant}-{seed}", [50, 50], [float(seed), seed + 1.0])
                for seed in seeds}

    runs = {"one": {"base": runs_of("base", "one", range(3)), "new": runs_of("new", "one", range(1))},
            "two": {"base": runs_of("base", "two", range(2)), "new": runs_of("new", "two", range(3))}}
    summary = write_comparison_report(tmp_path, runs, 100, missing=["one__new__seed01", "one__new__seed02",
                                                                    "two__base__seed02"])
    assert summary["across_tasks"]["auc"]["base"]["seeds_per_task"] == 2
    assert summary["against_baseline"]["auc"]["new"]["probability_of_improvement"]["seeds_per_task"] == [1, 2]
    text = (tmp_path / "comparison.md").read_text()
    assert "9 of 12 runs finished" in text
    # Score tables first (final return, AUC), then the two against the baseline.
    base_rows = [line for line in text.splitlines() if line.startswith("| base |")]
    new_rows = [line for line in text.splitlines() if line.startswith("| new |")]
    assert len(base_rows) == 2 and all(row.endswith("(k = 2) |") and "no interval" not in row for row in base_rows)
    # "new" has one seed on task "one": that cell and its IQM carry no interval (on "two" it has 3); its P(better)
    # has one, from resampling the baseline's 2 seeds.
    scores, against = new_rows[:2], new_rows[2:]
    assert len(new_rows) == 4 and all(row.count("(1 seed, no interval)") == 2 and "[" in row for row in scores)
    assert all(row.count("(1 seed, no interval)") == 1 and row.endswith("] (k = 1 vs 2) |") for row in against)


def test_the_probability_of_improvement_counts_wins_and_half_ties_per_task() -> None:
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
    by_hand = np.mean([np.mean([(a > b) + 0.5 * (a == b) for a in x[:, t] for b in y[:, t]]) for t in range(3)])
    assert float(probability_of_improvement(x, y)) == pytest.approx(by_hand)
    assert float(probability_of_improvement(x, y)) == pytest.approx(1.0 - float(probability_of_improvement(y, x)))
    assert float(probability_of_improvement(x, x)) == pytest.approx(0.5)
    assert float(probability_of_improvement(x + 100.0, x)) == 1.0
    # Mann-Whitney's U over all pairs, per task: the same number.
    u = stats.mannwhitneyu(x[:, 0], y[:, 0]).statistic
    assert float(probability_of_improvement(x[:, :1], y[:, :1])) == pytest.approx(u / (5 * 4))


def test_variants_get_their_published_settings_unless_fixed() -> None:
    base = preset("default")
    specs = comparison_specs(base, ["Pendulum-v1"], ["td3", "pe-td3"], ["proportional", "pal"], 2)
    assert [variant_of(s) for s in specs[:3]] == ["td3", "pe-td3-proportional", "pe-td3-pal"]
    assert [s.config.seed for s in specs] == [0, 0, 0, 1, 1, 1]
    pal = specs[2].config
    assert pal.prioritization == "pal" and pal.alpha == 0.4 and not pal.prioritized
    assert specs[1].config.alpha == 0.6 and specs[0].config.algo == "td3"
    fixed = comparison_specs(base.replace(alpha=0.5), ["Pendulum-v1"], ["pe-td3"], ["pal"], 1, frozenset({"alpha"}))
    assert fixed[0].config.alpha == 0.5


@pytest.mark.slow
def test_a_tiny_study_runs_resumably_and_writes_its_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "study"
    args = ["study", "--out", str(out), "--tasks", "Pendulum-v1,MountainCarContinuous-v0", "--algos", "td3,pe-td3",
            "--prioritizations", "proportional,pal", "--seeds", "2", "--steps", "120", "--workers", "2", "--quiet",
            "--preset", "default", "--set", "hidden_sizes=8,8", "--set", "random_steps=20",
            "--set", "learning_starts=20", "--set", "max_episode_steps=50"]
    assert main(args) == 0
    names = sorted(p.name for p in (out / "runs").iterdir())
    assert len(names) == 12 and "MountainCarContinuous-v0__pe-td3-pal__seed01" in names
    summary = json.loads((out / "comparison.json").read_text())
    assert set(summary["per_task"]) == {"Pendulum-v1", "MountainCarContinuous-v0"}
    assert set(summary["across_tasks"]["auc"]) == {"td3", "pe-td3-proportional", "pe-td3-pal"}
    before = {name: (out / "runs" / name / "episodes.csv").read_text() for name in names}
    assert main(args) == 0  # finished runs are not redone
    assert {name: (out / "runs" / name / "episodes.csv").read_text() for name in names} == before
    assert "tables in" in capsys.readouterr().out

    # A third seed, reported before it ran: the report holds the finished runs only, and says what it lacks.
    wider = [*args[:args.index("--seeds")], "--seeds", "3", *args[args.index("--seeds") + 2:], "--report-only"]
    assert main(wider) == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == names  # nothing started
    partial = json.loads((out / "comparison.json").read_text())
    assert len(partial["missing_runs"]) == 6 and all(name.endswith("seed02") for name in partial["missing_runs"])
    assert partial["per_task"] == summary["per_task"]  # the same runs, the same numbers
    assert "**Partial report**: 12 of 18 runs finished" in (out / "comparison.md").read_text()
    assert "(12 of 18 runs finished)" in capsys.readouterr().out
    # The baseline stays the first variant of --algos while its runs of the first task are all missing.
    for seed in (0, 1):
        (out / "runs" / f"Pendulum-v1__td3__seed0{seed}").rename(tmp_path / f"aside{seed}")
    assert main(wider) == 0
    partial = json.loads((out / "comparison.json").read_text())
    assert partial["baseline"] == "td3" and list(partial["per_task"]) == ["Pendulum-v1", "MountainCarContinuous-v0"]
    versus = partial["against_baseline"]["auc"]["pe-td3-pal"]
    assert "Pendulum-v1" not in versus and versus["MountainCarContinuous-v0"]["seeds"] == [0, 1]


def test_a_report_of_no_runs_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no run to report"):
        write_comparison_report(tmp_path, {"Pendulum-v1": {"td3": {}}}, 100)
    assert list(tmp_path.iterdir()) == []


def test_report_only_needs_a_finished_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["study", "--out", str(tmp_path / "s"), "--tasks", "Pendulum-v1", "--report-only"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "holds no finished run of this study" in err and err.count("\n") == 1
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--tasks", "NoSuchTask-v9"], "cannot make environment 'NoSuchTask-v9'"),
    (["--tasks", "Pendulum-v1", "--algos", "sac"], "--algos: unknown sac"),
    (["--tasks", "Pendulum-v1", "--prioritizations", "fifo"], "--prioritizations: unknown fifo"),
    (["--tasks", "Pendulum-v1", "--steps", "0"], "--steps must be positive"),
    (["--tasks", ","], "--tasks needs at least one value"),
])
def test_bad_study_arguments_are_one_line_and_make_nothing(args: list[str], message: str, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["study", "--out", str(tmp_path / "s"), *args])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and err.count("\n") == 1
    assert not (tmp_path / "s").exists()
