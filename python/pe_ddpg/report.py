"""The thesis's tables and figures, recomputed from a study's runs, beside the thesis's values.

The statistics (docs/results/reproduction.md explains the choices):

- episode intervals "a-b" are episodes a+1 ... b (1-based), so "50-100" is 50
  episodes and the intervals do not overlap;
- Table 5.3, mean return: the mean over seeds of each seed's mean return over
  the interval (equal to the mean over all episodes of all seeds in it);
- Table 5.4, standard deviation of return: over all episodes of all seeds in
  the interval, pooled (it includes the spread across seeds and within runs);
- Table 5.5, total |TD error|: per episode, the sum of |TD error| over every
  transition its updates sampled (``td_abs_sum`` of episodes.csv), averaged like 5.3;
- Table 5.6, standard deviation of that per-episode total, pooled like 5.4;
- every cell carries a 95% percentile bootstrap interval over seeds (seeds
  resampled with replacement, 10,000 times), and so does the PE-DDPG minus
  DDPG difference (each algorithm's seeds resampled independently);
- beside the thesis's intervals, the mean return per 10-episode block of the
  first 100 episodes (where the thesis sees PE-DDPG's early lead), the same way;
- the study's cost: runs, environment steps, wall hours summed over runs, and
  environment steps per second per worker (a worker runs one run at a time).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Intervals", "RunSet", "block_intervals", "bootstrap_interval", "interval_statistics", "load_run_set",
           "study_cost", "thesis_results", "write_reproduction_report", "write_sweep_report"]

ALGORITHM_NAMES = {"ddpg": "DDPG", "pe-ddpg": "PE-DDPG"}
TABLES = {
    "mean_return": "Table 5.3: mean episode return",
    "std_return": "Table 5.4: standard deviation of episode return",
    "td_total": "Table 5.5: total |TD error| per episode",
    "td_std": "Table 5.6: standard deviation of the total |TD error| per episode",
}
BOOTSTRAP_SAMPLES = 10_000
BLOCK_EPISODES, BLOCKS_UNTIL = 10, 100
Intervals = Sequence[tuple[int, int]]


def thesis_results() -> dict[str, Any]:
    """The thesis's Tables 5.3-5.6 and wall times (chapter 5), as shipped with the package."""
    text = resources.files("pe_ddpg").joinpath("thesis_results.json").read_text()
    results: dict[str, Any] = json.loads(text)
    return results


def thesis_intervals() -> list[tuple[int, int]]:
    return [_parse_interval(name) for name in thesis_results()["intervals"]]


@dataclass(frozen=True)
class RunSet:
    """Per-episode records of one algorithm's runs: one row per seed, one column per episode."""

    seeds: list[int]
    returns: np.ndarray
    td_totals: np.ndarray
    wall_seconds: np.ndarray
    steps: np.ndarray

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("a RunSet needs at least one run")


def load_run_set(paths: dict[int, Path]) -> RunSet:
    """Read the episodes.csv of each seed's run folder; runs are cut to the shortest one."""
    tables = {seed: _read_csv(path / "episodes.csv") for seed, path in sorted(paths.items())}
    length = min(len(table["return"]) for table in tables.values())
    seeds = list(tables)

    def matrix(column: str) -> np.ndarray:
        return np.array([tables[seed][column][:length] for seed in seeds], dtype=float)

    return RunSet(seeds, matrix("return"), matrix("td_abs_sum"), matrix("wall_seconds"), matrix("steps"))


def block_intervals(episodes: int) -> list[tuple[int, int]]:
    """The 10-episode blocks of the first 100 episodes (or of as many as there are)."""
    last = min(episodes, BLOCKS_UNTIL)
    return [(start, start + BLOCK_EPISODES) for start in range(0, last - BLOCK_EPISODES + 1, BLOCK_EPISODES)]


def study_cost(runs: dict[str, RunSet]) -> dict[str, float]:
    """Runs, environment steps, wall hours (summed over runs) and steps per second per worker."""
    steps = sum(float(run.steps.sum()) for run in runs.values())
    seconds = sum(float(run.wall_seconds.sum()) for run in runs.values())
    return {"runs": sum(len(run.seeds) for run in runs.values()), "environment_steps": steps,
            "wall_hours": seconds / 3600.0, "steps_per_second_per_worker": steps / seconds if seconds else math.nan}


def _cost_lines(cost: dict[str, float]) -> list[str]:
    return ["## Cost", "",
            f"{int(cost['runs'])} runs, {cost['environment_steps']:,.0f} environment steps, "
            f"{cost['wall_hours']:.2f} wall hours summed over runs, "
            f"{cost['steps_per_second_per_worker']:.0f} environment steps per second per worker "
            "(one run per worker, one torch thread each).", ""]


def _mean(values: np.ndarray) -> np.ndarray:
    return np.asarray(values.mean(axis=(-2, -1)))


def _pooled_std(values: np.ndarray) -> np.ndarray:
    flat = values.reshape(*values.shape[:-2], -1)
    if flat.shape[-1] < 2:
        return np.full(flat.shape[:-1], math.nan)
    return np.asarray(flat.std(axis=-1, ddof=1))


# Each statistic maps arrays of shape (..., seeds, episodes) to shape (...),
# so that a whole chunk of bootstrap resamples is computed at once.
STATISTICS: dict[str, tuple[str, Callable[[np.ndarray], np.ndarray]]] = {
    "mean_return": ("returns", _mean),
    "std_return": ("returns", _pooled_std),
    "td_total": ("td_totals", _mean),
    "td_std": ("td_totals", _pooled_std),
}


def bootstrap_interval(values: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
                       other: np.ndarray | None = None, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap over rows (seeds) of ``statistic(values)``, or of
    ``statistic(values) - statistic(other)`` with both resampled independently."""
    draws = []
    for start in range(0, BOOTSTRAP_SAMPLES, _CHUNK):
        count = min(_CHUNK, BOOTSTRAP_SAMPLES - start)
        draw = statistic(values[rng.integers(0, len(values), (count, len(values)))])
        if other is not None:
            draw = draw - statistic(other[rng.integers(0, len(other), (count, len(other)))])
        draws.append(draw)
    tail = (1.0 - level) / 2.0 * 100.0
    low, high = np.nanpercentile(np.concatenate(draws), [tail, 100.0 - tail])
    return float(low), float(high)


_CHUNK = 500


def interval_statistics(runs: dict[str, RunSet], intervals: Intervals, seed: int = 0,
                        tables: Sequence[str] = tuple(STATISTICS)) -> dict[str, Any]:
    """The cells of ``tables``: per interval, per run set, the value and its bootstrap interval,
    and the PE-DDPG minus DDPG difference with its interval."""
    rng = np.random.default_rng(seed)
    cells: dict[str, Any] = {}
    for table in tables:
        field, statistic = STATISTICS[table]
        rows = []
        for start, end in intervals:
            row: dict[str, Any] = {"interval": f"{start}-{end}"}
            window = {algo: getattr(run, field)[:, start:end] for algo, run in runs.items()
                      if getattr(run, field).shape[1] >= end}
            for algo, values in window.items():
                row[algo] = {"value": float(statistic(values)), "ci95": bootstrap_interval(values, statistic, rng)}
            if {"pe-ddpg", "ddpg"} <= set(window):
                row["difference"] = {
                    "value": float(statistic(window["pe-ddpg"]) - statistic(window["ddpg"])),
                    "ci95": bootstrap_interval(window["pe-ddpg"], statistic, rng, other=window["ddpg"])}
            rows.append(row)
        cells[table] = rows
    return cells


def write_reproduction_report(root: Path, runs: dict[str, RunSet], *, title: str,
                              intervals: Intervals | None = None, command: str = "") -> None:
    """tables.md, summary.json and the figures (Fig. 5.2 and 5.3) in ``root``."""
    intervals = list(intervals or thesis_intervals())
    thesis = thesis_results()
    tables = interval_statistics(runs, intervals)
    blocks = interval_statistics(runs, block_intervals(min(run.returns.shape[1] for run in runs.values())),
                                 seed=1, tables=("mean_return",))["mean_return"]
    wall = {algo: float(np.mean(run.wall_seconds)) / 60.0 for algo, run in runs.items()}
    cost = study_cost(runs)
    summary = {"title": title, "command": command, "seeds": {algo: run.seeds for algo, run in runs.items()},
               "episodes": {algo: int(run.returns.shape[1]) for algo, run in runs.items()},
               "tables": tables, "blocks": blocks, "wall_minutes_per_episode": wall, "cost": cost,
               "thesis": thesis}
    (root / "summary.json").write_text(json.dumps(summary, indent=1))

    lines = [f"# {title}", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    sizes = ", ".join(f"{ALGORITHM_NAMES[algo]} {len(run.seeds)} seeds x {run.returns.shape[1]} episodes"
                      for algo, run in runs.items())
    lines += [f"Runs: {sizes}. Thesis: 20 seeds x 500 episodes. Brackets: 95% bootstrap interval over seeds.", ""]
    for table, heading in TABLES.items():
        lines += [f"## {heading}", "", _markdown_table(tables[table], thesis, table), ""]
    if blocks:
        lines += [f"## Mean episode return per {BLOCK_EPISODES}-episode block", "",
                  "Episodes a-b are a+1 ... b. Brackets: 95% bootstrap interval over seeds.", "",
                  "| episodes | DDPG | PE-DDPG | PE-DDPG - DDPG |", "| --- | --- | --- | --- |"]
        lines += [f"| {row['interval']} | " + " | ".join(_cell(row.get(key)) for key in ("ddpg", "pe-ddpg",
                                                                                        "difference")) + " |"
                  for row in blocks]
        lines.append("")
    lines += _cost_lines(cost)
    lines += ["## Wall time per episode (minutes)", "", "| | ours | thesis |", "| --- | --- | --- |"]
    for algo, minutes in wall.items():
        name = ALGORITHM_NAMES[algo]
        lines.append(f"| {name} | {minutes:.4f} | {thesis['wall_minutes_per_episode'][name]} |")
    if {"ddpg", "pe-ddpg"} <= set(wall):
        theirs = thesis["wall_minutes_per_episode"]
        ratio = wall["pe-ddpg"] / wall["ddpg"]
        lines.append(f"| PE-DDPG / DDPG | {ratio:.3f} | {theirs['PE-DDPG'] / theirs['DDPG']:.3f} |")
    (root / "tables.md").write_text("\n".join(lines) + "\n")

    _plot_curves(root / "fig_5_2_return.png", {ALGORITHM_NAMES[a]: r.returns for a, r in runs.items()},
                 "Return per episode (mean over seeds, 95% interval of the mean)", "return")
    _plot_curves(root / "fig_5_3_td_error.png", {ALGORITHM_NAMES[a]: r.td_totals for a, r in runs.items()},
                 "Total |TD error| per episode (mean over seeds)", "sum of |TD error| over the sampled transitions")


def write_sweep_report(root: Path, param: str, runs: dict[str, RunSet], *, command: str = "") -> None:
    """sweep.md, sweep.json and one figure: the return per episode for each value of ``param``,
    and per thesis interval the mean return over seeds with its 95% bootstrap interval."""
    intervals = [(start, end) for start, end in thesis_intervals()
                 if all(run.returns.shape[1] >= end for run in runs.values())]
    rng = np.random.default_rng(0)
    cells = {value: [{"value": float(_mean(run.returns[:, start:end])),
                      "ci95": bootstrap_interval(run.returns[:, start:end], _mean, rng)}
                     for start, end in intervals]
             for value, run in runs.items()}
    cost = study_cost(runs)
    (root / "sweep.json").write_text(json.dumps({"param": param, "command": command,
                                                 "intervals": [f"{a}-{b}" for a, b in intervals],
                                                 "mean_return": cells, "cost": cost,
                                                 "seeds": {v: r.seeds for v, r in runs.items()}}, indent=1))
    header = "| " + param + " | " + " | ".join(f"{a}-{b}" for a, b in intervals) + " |"
    lines = [f"# PE-DDPG with several values of {param}", "", f"Command: `{command}`" if command else "", "",
             "Mean episode return per interval (episodes a-b are a+1 ... b): the mean over seeds, in brackets "
             "its 95% bootstrap interval over seeds.", "", header, "|" + " --- |" * (len(intervals) + 1)]
    lines += [f"| {value} ({len(runs[value].seeds)} seeds) | " + " | ".join(_cell(cell) for cell in row) + " |"
              for value, row in cells.items()]
    lines += ["", *_cost_lines(cost)]
    (root / "sweep.md").write_text("\n".join(lines) + "\n")
    _plot_curves(root / f"fig_sweep_{param}.png", {f"{param} = {v}": r.returns for v, r in runs.items()},
                 f"PE-DDPG, return per episode for each {param}", "return")


def _markdown_table(rows: list[dict[str, Any]], thesis: dict[str, Any], table: str) -> str:
    names = list(thesis["intervals"])
    header = ("| episodes | DDPG | DDPG (thesis) | PE-DDPG | PE-DDPG (thesis) | PE-DDPG - DDPG | (thesis) |\n"
              "| --- | --- | --- | --- | --- | --- | --- |")
    lines = [header]
    for row in rows:
        reference = thesis["tables"][table]
        index = names.index(row["interval"]) if row["interval"] in names else None
        ours = [_cell(row.get(key)) for key in ("ddpg", "pe-ddpg", "difference")]
        theirs = [f"{reference[name][index]:.2f}" if index is not None else "" for name in ("DDPG", "PE-DDPG")]
        gap = (f"{reference['PE-DDPG'][index] - reference['DDPG'][index]:.2f}" if index is not None else "")
        lines.append(f"| {row['interval']} | {ours[0]} | {theirs[0]} | {ours[1]} | {theirs[1]} | {ours[2]} | {gap} |")
    return "\n".join(lines)


def _cell(entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "n/a"
    low, high = entry["ci95"]
    return f"{entry['value']:.1f} [{low:.1f}, {high:.1f}]"


def _plot_curves(path: Path, curves: dict[str, np.ndarray], title: str, ylabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(8, 4.5))
    for label, values in curves.items():
        episodes = np.arange(1, values.shape[1] + 1)
        mean = values.mean(axis=0)
        axes.plot(episodes, mean, label=f"{label} ({values.shape[0]} seeds)", linewidth=1.2)
        if values.shape[0] > 1:
            half_width = 1.96 * values.std(axis=0, ddof=1) / math.sqrt(values.shape[0])
            axes.fill_between(episodes, mean - half_width, mean + half_width, alpha=0.25)
    axes.set_xlabel("episode")
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend(loc="best")  # named: a default "best" warns when placing it takes over 1 s (a busy machine)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _read_csv(path: Path) -> dict[str, list[float]]:
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path} has no episodes")
    return {key: [float(row[key]) for row in rows] for key in rows[0]}


def _parse_interval(name: str) -> tuple[int, int]:
    start, end = name.split("-")
    return int(start), int(end)
