"""Comparing learners across tasks: per-task scores with intervals, and the across-task IQM of Agarwal et al.

What ``pe-ddpg study`` reports, following the protocol of Agarwal et al. (2021,
"Deep Reinforcement Learning at the Edge of the Statistical Precipice"):

- each run is scored from its episodes.csv: its **final return**, the mean
  return of the episodes that end in the last 10% of the run's environment
  steps, and its **area under the learning curve** (AUC), the mean return over
  the whole run with each episode weighted by its steps (the area under return
  against steps, divided by the steps); the last episode, which the step budget
  cuts short, is left out of both, since its return covers part of an episode;
  where every run has evaluation episodes (``--set eval_every=N``), a third
  score, the **evaluation return**: the mean return of the run's last
  evaluation (deterministic policy, no noise, at the end of the run);
- per task and variant: the mean over seeds with a 95% percentile bootstrap
  interval over seeds (10,000 resamples);
- across tasks: scores are min-max normalized per task over every run of that
  task (0 the worst run's score, 1 the best's), and the **interquartile mean**
  (the mean of the middle 50% of all normalized run scores of a variant) is
  given with a 95% **stratified** bootstrap interval: seeds are resampled with
  replacement within each task, independently across tasks;
- against the first variant (the baseline: ``td3`` in tools/beyond.sh): per task,
  the mean over seeds of each variant's score minus the baseline's on the same
  seed (runs of one seed share the environment's seed, the networks'
  initialization and the warm-up actions), with a 95% bootstrap interval over
  seeds; across tasks, the **probability of improvement** of Agarwal et al.:
  the chance that a run of the variant scores above a run of the baseline on
  the same task (ties count one half), averaged over tasks, with a 95%
  stratified bootstrap interval (each variant's seeds resampled within each
  task).

Agarwal et al.'s own package, rliable, is not used: its bootstrap comes from
``arch``, whose 7.2 release fails to import beside pandas 3.1 (a TypeError in
``deprecate_kwarg``); the few lines below compute the same statistics.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .report import bootstrap_interval

__all__ = ["RunScores", "interquartile_mean", "probability_of_improvement", "score_run", "stratified_interval",
           "write_comparison_report"]

FINAL_FRACTION = 0.1
BOOTSTRAP_SAMPLES = 10_000
CURVE_POINTS = 50
# The scores a report gives, with their headings in the tables and after "Against <baseline>:". The evaluation
# return is given where every run of the study has evaluations (eval_every set).
METRICS = {"final_return": ("Final return (episodes ending in the last 10% of steps)", "final return"),
           "auc": ("Area under the learning curve (step-weighted mean return)", "area under the curve"),
           "evaluation_return": ("Evaluation return (the last evaluation's mean over its episodes, no exploration "
                                 "noise)", "evaluation return")}


@dataclass(frozen=True)
class RunScores:
    """One run's scores and its learning curve on a common step grid."""

    final_return: float
    auc: float
    curve: np.ndarray
    """The return of the latest finished episode at each of CURVE_POINTS evenly spaced steps (nan before the first)."""
    evaluation_return: float = math.nan
    """The mean return of the run's last evaluation (evaluations.csv; at the run's end), nan without one."""


def score_run(path: Path, budget_steps: int) -> RunScores:
    """The scores of the run in ``path`` (its episodes.csv), over a budget of ``budget_steps`` steps.

    The episode that ends at step ``budget_steps`` is the one the budget cut short (the loop ends the run there)
    and is left out, unless it is the run's only one. An episode that ended on its own at that very step is left
    out with it: episodes.csv does not say why an episode ended, and it is at most one episode per run.
    """
    with (path / "episodes.csv").open(newline="") as handle:
        rows = [(float(row["total_steps"]), float(row["steps"]), float(row["return"]))
                for row in csv.DictReader(handle)]
    if not rows:
        raise ValueError(f"{path} has no episodes")
    if len(rows) > 1 and rows[-1][0] >= budget_steps:
        rows.pop()
    ends, lengths, returns = (np.array(column) for column in zip(*rows, strict=True))
    final = returns[ends > (1.0 - FINAL_FRACTION) * budget_steps]
    if final.size == 0:  # a run whose last episode alone spans the last tenth
        final = returns[-1:]
    grid = np.linspace(budget_steps / CURVE_POINTS, budget_steps, CURVE_POINTS)
    latest = np.searchsorted(ends, grid, side="right") - 1
    curve = np.where(latest >= 0, returns[np.maximum(latest, 0)], math.nan)
    evaluations = path / "evaluations.csv"
    evaluation = math.nan
    if evaluations.exists():
        with evaluations.open(newline="") as handle:
            last = list(csv.DictReader(handle))[-1:]
        evaluation = float(last[0]["mean_return"]) if last else math.nan
    return RunScores(float(final.mean()), float(np.dot(lengths, returns) / lengths.sum()), curve, evaluation)


def interquartile_mean(scores: np.ndarray) -> np.ndarray:
    """The mean of the middle 50% of the scores in the last two axes (seeds x tasks), pooled; a quarter of them
    (rounded down) is cut at each end, as scipy.stats.trim_mean(..., 0.25) does."""
    pooled = np.sort(scores.reshape(*scores.shape[:-2], -1), axis=-1)
    cut = int(0.25 * pooled.shape[-1])
    return np.asarray(pooled[..., cut:pooled.shape[-1] - cut].mean(axis=-1))


def stratified_interval(scores: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
                        level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap of ``statistic`` over a (seeds, tasks) array, seeds resampled within each task.

    ``statistic`` maps (..., seeds, tasks) to (...).
    """
    return _percentile_interval(lambda count: statistic(_resampled(scores, count, rng)), level)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 for a run X of one variant and a run Y of another on the same task, averaged over
    tasks: ``x`` and ``y`` are (..., seeds, tasks) scores (their seed counts may differ)."""
    greater = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    ties = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return np.asarray((greater + 0.5 * ties).mean(axis=-1))


def _improvement_interval(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                          level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap of probability_of_improvement, each variant's seeds resampled within each task."""
    return _percentile_interval(
        lambda count: probability_of_improvement(_resampled(x, count, rng), _resampled(y, count, rng)), level)


def _resampled(scores: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` bootstrap copies of a (seeds, tasks) array, seeds drawn with replacement within each task."""
    rows = rng.integers(0, scores.shape[0], (count, *scores.shape))
    return np.take_along_axis(np.broadcast_to(scores, (count, *scores.shape)), rows, axis=1)


def _percentile_interval(draw: Callable[[int], np.ndarray], level: float) -> tuple[float, float]:
    """The central ``level`` interval of BOOTSTRAP_SAMPLES statistics, which ``draw(count)`` makes 500 at a time
    (memory stays bounded)."""
    draws = [draw(min(500, BOOTSTRAP_SAMPLES - start)) for start in range(0, BOOTSTRAP_SAMPLES, 500)]
    tail = (1.0 - level) / 2.0 * 100.0
    low, high = np.percentile(np.concatenate(draws), [tail, 100.0 - tail])
    return float(low), float(high)


def write_comparison_report(root: Path, runs: Mapping[str, Mapping[str, Mapping[int, Path]]], budget_steps: int,
                            *, command: str = "", seed: int = 0, missing: Sequence[str] = (),
                            title: str = "Prioritization variants compared") -> dict[str, Any]:
    """comparison.md (headed ``title``), comparison.json and one figure per task, from ``runs[task][variant][seed]``
    run folders.

    missing: the names of the study's runs that are not finished and not in ``runs``; a report with some is
    marked partial.
    """
    rng = np.random.default_rng(seed)
    # The order of ``runs`` gives the tables' order and the baseline, even where a variant has no run yet.
    variants = list(dict.fromkeys(v for by_variant in runs.values() for v in by_variant))
    scores = {task: {variant: {s: score_run(path, budget_steps) for s, path in sorted(by_seed.items())}
                     for variant, by_seed in by_variant.items() if by_seed}
              for task, by_variant in runs.items() if any(by_variant.values())}
    tasks = list(scores)
    if not tasks:
        raise ValueError("no run to report: every task's and variant's run mapping is empty")
    every_run = [run for by_variant in scores.values() for by_seed in by_variant.values() for run in by_seed.values()]
    metrics = [metric for metric in METRICS
               if metric != "evaluation_return" or all(math.isfinite(run.evaluation_return) for run in every_run)]
    per_task: dict[str, Any] = {}
    for task, by_variant in scores.items():
        per_task[task] = {}
        for variant, by_seed in by_variant.items():
            entry: dict[str, Any] = {"seeds": sorted(by_seed)}
            for metric in metrics:
                values = np.array([getattr(run, metric) for run in by_seed.values()])[:, None]
                entry[metric] = {"value": float(values.mean()),
                                 "ci95": bootstrap_interval(values, _mean_over_seeds, rng)}
            per_task[task][variant] = entry

    across: dict[str, Any] = {}
    for metric in metrics:
        normalized = _normalized(scores, metric)
        across[metric] = {}
        for variant in variants:
            if not all(variant in normalized[task] for task in tasks):
                continue
            seeds = min(len(normalized[task][variant]) for task in tasks)
            matrix = np.array([normalized[task][variant][:seeds] for task in tasks]).T  # (seeds, tasks)
            across[metric][variant] = {
                "iqm": float(interquartile_mean(matrix)),
                "ci95": stratified_interval(matrix, interquartile_mean, rng),
                "seeds_per_task": seeds}

    baseline = variants[0]
    against: dict[str, Any] = {metric: {} for metric in metrics}
    for metric in against:
        for variant in variants[1:]:
            versus: dict[str, Any] = {}
            for task in tasks:
                by_seed, base = scores[task].get(variant, {}), scores[task].get(baseline, {})
                paired = sorted(set(by_seed) & set(base))
                if paired:
                    differences = np.array([getattr(by_seed[s], metric) - getattr(base[s], metric)
                                            for s in paired])[:, None]
                    versus[task] = {"value": float(differences.mean()), "seeds": paired,
                                    "ci95": bootstrap_interval(differences, _mean_over_seeds, rng)}
            if all(variant in scores[task] and baseline in scores[task] for task in tasks):
                x, y = (_score_matrix(scores, name, metric, tasks) for name in (variant, baseline))
                versus["probability_of_improvement"] = {"value": float(probability_of_improvement(x, y)),
                                                        "ci95": _improvement_interval(x, y, rng),
                                                        "seeds_per_task": [len(x), len(y)]}
            against[metric][variant] = versus

    summary = {"command": command, "budget_steps": budget_steps, "missing_runs": list(missing),
               "metrics": metrics, "per_task": per_task, "across_tasks": across,
               "baseline": baseline, "against_baseline": against,
               "protocol": "final return: mean of episodes ending in the last 10% of steps; auc: step-weighted mean "
                           "return; 95% bootstrap over seeds; across tasks: IQM of per-task min-max normalized "
                           "scores, 95% stratified bootstrap; against the baseline: per-task mean of seed-paired "
                           "differences, 95% bootstrap over seeds, and the probability of improvement averaged over "
                           "tasks, 95% stratified bootstrap"}
    (root / "comparison.json").write_text(json.dumps(summary, indent=1))
    (root / "comparison.md").write_text(_markdown(title, summary, tasks, variants))
    for task in tasks:
        _plot_task(root / f"fig_{_file_name(task)}.png", task, scores[task], budget_steps, rng)
    return summary


def _score_matrix(scores: Mapping[str, Mapping[str, Mapping[int, RunScores]]], variant: str, metric: str,
                  tasks: list[str]) -> np.ndarray:
    """(seeds, tasks) raw scores of a variant, its first common number of seeds on every task."""
    seeds = min(len(scores[task][variant]) for task in tasks)
    matrix = np.array([[getattr(run, metric) for run in list(scores[task][variant].values())[:seeds]]
                       for task in tasks])
    return np.asarray(matrix.T)


def _mean_over_seeds(values: np.ndarray) -> np.ndarray:
    return np.asarray(values.mean(axis=(-2, -1)))


def _normalized(scores: Mapping[str, Mapping[str, Mapping[int, RunScores]]], metric: str) -> dict[str, Any]:
    normalized: dict[str, Any] = {}
    for task, by_variant in scores.items():
        values = [getattr(run, metric) for by_seed in by_variant.values() for run in by_seed.values()]
        low, high = min(values), max(values)
        span = high - low if high > low else 1.0
        normalized[task] = {variant: [(getattr(run, metric) - low) / span for run in by_seed.values()]
                            for variant, by_seed in by_variant.items()}
    return normalized


def _cell(entry: Mapping[str, Any], seeds: int, key: str = "value", signed: bool = False) -> str:
    """A value and its interval; with one seed, the value alone (a bootstrap over one seed has no width)."""
    # Returns are in the hundreds or thousands; normalized scores lie in [0, 1].
    digits = 1 if signed or abs(entry[key]) >= 10 else 3
    form = f"{'+' if signed else ''}.{digits}f"
    if seeds < 2:
        return f"{entry[key]:{form}} (1 seed, no interval)"
    low, high = entry["ci95"]
    return f"{entry[key]:{form}} [{low:{form}}, {high:{form}}]"


def _markdown(title: str, summary: Mapping[str, Any], tasks: list[str], variants: list[str]) -> str:
    lines = [f"# {title}", ""]
    if summary["command"]:
        lines += [f"Command: `{summary['command']}`", ""]
    lines += [f"Budget: {summary['budget_steps']:,} environment steps per run. Brackets: 95% bootstrap intervals "
              "(module pe_ddpg.comparison says how each number is computed).", ""]
    missing = summary["missing_runs"]
    if missing:
        finished = sum(len(entry["seeds"]) for by_task in summary["per_task"].values() for entry in by_task.values())
        named = ", ".join(missing) if len(missing) <= 12 else f"{len(missing)} runs (comparison.json lists them)"
        lines += [f"**Partial report**: {finished} of {finished + len(missing)} runs finished; not yet in: {named}. "
                  "Across tasks, a variant is scored on its first k seeds of every task, k the fewest it has "
                  "finished on any task (shown as k = ...; for P(better), the variant's k vs the baseline's).", ""]

    def across_cell(entry: Mapping[str, Any], key: str) -> str:
        # One count for a variant's IQM; the variant's and the baseline's for P(better), whose bootstrap resamples
        # both: an interval exists where either has two seeds.
        counts = entry["seeds_per_task"] if isinstance(entry["seeds_per_task"], list) else [entry["seeds_per_task"]]
        note = f" (k = {' vs '.join(str(k) for k in counts)})" if missing and max(counts) > 1 else ""
        return _cell(entry, max(counts), key) + note
    for metric, (heading, _) in ((metric, METRICS[metric]) for metric in summary["metrics"]):
        lines += [f"## {heading}", "", "| variant | " + " | ".join(tasks) + " | IQM of normalized scores |",
                  "| --- |" + " --- |" * (len(tasks) + 1)]
        for variant in variants:
            cells = [_cell(summary["per_task"][task][variant][metric], len(summary["per_task"][task][variant]["seeds"]))
                     if variant in summary["per_task"][task] else "n/a" for task in tasks]
            across = summary["across_tasks"][metric].get(variant)
            cells.append(across_cell(across, "iqm") if across else "n/a")
            lines.append(f"| {variant} | " + " | ".join(cells) + " |")
        lines.append("")
    baseline = summary["baseline"]
    for metric, (_, heading) in ((metric, METRICS[metric]) for metric in summary["metrics"]):
        lines += [f"## Against {baseline}: {heading}", "",
                  f"Per task: the variant's score minus {baseline}'s on the same seed, mean over seeds. Last "
                  f"column: the probability that a run of the variant beats a run of {baseline} on the same task, "
                  "averaged over tasks (0.5: no difference).", "",
                  "| variant | " + " | ".join(tasks) + f" | P(better than {baseline}) |",
                  "| --- |" + " --- |" * (len(tasks) + 1)]
        for variant, entry in summary["against_baseline"][metric].items():
            cells = [_cell(entry[task], len(entry[task]["seeds"]), signed=True) if task in entry else "n/a"
                     for task in tasks]
            chance = entry.get("probability_of_improvement")
            cells.append(across_cell(chance, "value") if chance else "n/a")
            lines.append(f"| {variant} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _plot_task(path: Path, task: str, by_variant: Mapping[str, Mapping[int, RunScores]], budget_steps: int,
               rng: np.random.Generator) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.linspace(budget_steps / CURVE_POINTS, budget_steps, CURVE_POINTS)
    figure, axes = plt.subplots(figsize=(8, 4.5))
    for variant, by_seed in by_variant.items():
        curves = np.array([run.curve for run in by_seed.values()])
        # Per step of the grid, the seeds that have finished an episode by then.
        columns = [column[np.isfinite(column)] for column in curves.T]
        mean = np.array([column.mean() if column.size else math.nan for column in columns])
        # The tables' interval, per step: a percentile bootstrap of the mean over seeds.
        band = np.array([bootstrap_interval(column[:, None], _mean_over_seeds, rng) if column.size > 1
                         else (math.nan, math.nan) for column in columns])
        axes.plot(grid, mean, label=f"{variant} ({len(curves)} seeds)", linewidth=1.2)
        axes.fill_between(grid, band[:, 0], band[:, 1], alpha=0.2)
    axes.set_xlabel("environment steps")
    axes.set_ylabel("episode return")
    axes.set_title(f"{task}\nreturn of the latest episode: mean over seeds, 95% bootstrap interval")
    axes.grid(alpha=0.3)
    axes.legend(loc="best")  # named: a default "best" warns when placing it takes over 1 s (a busy machine)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _file_name(task: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in task)
