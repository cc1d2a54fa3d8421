"""Evaluation episodes during training (eval_every, eval_episodes): when they run, what they write, and that they
change nothing that training computes."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from pe_ddpg import evaluate, load_agent, preset, train
from pe_ddpg.evaluation import EVALUATION_STREAM
from pe_ddpg.run_folder import EVALUATION_COLUMNS

# 100-step episodes of Pendulum, small networks, few updates.
FAST = {"episodes": 3, "max_episode_steps": 100, "hidden_sizes": (16, 16), "checkpoint_every": 1,
        "learning_starts": 50, "random_steps": 50, "batch_size": 16, "replay_period": 4}


def table(path: Path, drop: tuple[str, ...] = ("wall_seconds",)) -> list[dict[str, str]]:
    with path.open() as handle:
        return [{key: value for key, value in row.items() if key not in drop} for row in csv.DictReader(handle)]


@pytest.mark.parametrize(("every", "evaluated_at"), [(150, [200, 300]), (100, [100, 200, 300])])
def test_evaluations_follow_each_multiple_of_eval_every_and_the_end(tmp_path: Path, every: int,
                                                                    evaluated_at: list[int]) -> None:
    config = preset("default", **FAST, eval_every=every, eval_episodes=2)
    train(config, out=tmp_path / "run", progress=False)
    evaluations = table(tmp_path / "run" / "evaluations.csv")
    assert list(evaluations[0]) == list(EVALUATION_COLUMNS)
    assert [int(row["total_steps"]) for row in evaluations] == evaluated_at
    assert [int(row["episode"]) for row in evaluations] == [steps // 100 for steps in evaluated_at]
    for row in evaluations:
        low, mean, high = (float(row[name]) for name in ("min_return", "mean_return", "max_return"))
        assert low <= mean <= high and float(row["std_return"]) >= 0


def test_evaluating_changes_nothing_that_training_computes(tmp_path: Path) -> None:
    plain = train(preset("default", **FAST), out=tmp_path / "plain", progress=False)
    evaluated = train(preset("default", **FAST, eval_every=100, eval_episodes=3), out=tmp_path / "evaluated",
                      progress=False)
    assert not (tmp_path / "plain" / "evaluations.csv").exists()
    assert table(tmp_path / "plain" / "episodes.csv") == table(tmp_path / "evaluated" / "episodes.csv")
    assert plain.returns == evaluated.returns


def test_the_last_evaluation_is_the_final_policy_on_its_own_seeded_task(tmp_path: Path) -> None:
    config = preset("default", **FAST, eval_every=1000, eval_episodes=3)
    train(config, out=tmp_path / "run", progress=False)
    [row] = table(tmp_path / "run" / "evaluations.csv")
    # Played again from outside: the final agent, a new instance of the task, the first evaluation's seed.
    agent, saved = load_agent(tmp_path / "run")
    seed = int(np.random.SeedSequence(config.seed, spawn_key=(EVALUATION_STREAM, 0)).generate_state(1)[0])
    again = evaluate(agent, saved, episodes=3, seed=seed)
    assert float(row["mean_return"]) == pytest.approx(again.mean, rel=1e-12)
    assert float(row["min_return"]) == pytest.approx(min(again.returns), rel=1e-12)


def test_a_resumed_run_evaluates_as_one_never_stopped(tmp_path: Path) -> None:
    config = preset("default", **{**FAST, "episodes": 4}, eval_every=100, eval_episodes=2)
    train(config, out=tmp_path / "straight", progress=False)
    train(config, out=tmp_path / "stopped", progress=False, stop_after=2)
    # The evaluation after episode 3 was written but its checkpoint was lost: done again on resume, not twice.
    stopped = tmp_path / "stopped"
    with (stopped / "evaluations.csv").open("a") as handle:
        handle.write("3,300,-1.0,0.0,-1.0,-1.0\n")
    assert len(table(stopped / "evaluations.csv")) == 3
    train(config, out=stopped, resume=True, progress=False)
    assert table(stopped / "evaluations.csv") == table(tmp_path / "straight" / "evaluations.csv")
    assert len(table(stopped / "evaluations.csv")) == 4
