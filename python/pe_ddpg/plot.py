"""Learning curves of runs and studies in one figure: what a control engineer looks at before reading a table.

Each run folder is drawn as its return per episode (faint) and the running mean of that return over the last
``window`` episodes (solid), against episodes, environment steps or the wall-clock time of training. A study's
folder (``runs/`` inside, as ``pe-ddpg reproduce``, ``sweep`` and ``study`` write it) is drawn as one curve per
variant: the mean over seeds of the seeds' running means, with a band that is the 95% percentile bootstrap
interval of that mean over seeds (the interval the study reports use, :func:`pe_ddpg.report.bootstrap_interval`),
on a grid of at most GRID_POINTS positions shared by the seeds. A run whose folder has an evaluations.csv
(evaluation episodes, EVALUATION_COLUMNS) gets its evaluation returns drawn beside, as markers. Where a run is a
real-time one (``pe-ddpg train --realtime``), a panel below shows its achieved control period per episode (median
and p99, PERIOD_COLUMNS) against the target period.

A run still writing can be plotted: a torn last line of its episodes.csv is left out.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from ._files import atomic_write
from .config import ConfigError
from .report import bootstrap_interval

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["DPI", "EVALUATION_COLUMNS", "FIGURE_INCHES", "PERIOD_COLUMNS", "X_AXES", "RunCurve", "XAxis",
           "learning_curves", "plot_runs", "read_run", "read_study"]

XAxis = Literal["episodes", "steps", "time"]
X_AXES: tuple[str, ...] = get_args(XAxis)
X_LABELS = {"episodes": "episode", "steps": "environment steps", "time": "wall-clock seconds of training"}
RUNNING_MEAN_EPISODES = 10
GRID_POINTS = 100
FIGURE_INCHES = (9.0, 5.0)
DPI = 100
EVALUATIONS_FILE = "evaluations.csv"
EVALUATION_COLUMNS = ("total_steps", "mean_return")
"""The columns of evaluations.csv that are drawn: the training step of each evaluation and its mean return."""
PERIOD_COLUMNS = ("period_median_ms", "period_p99_ms")
"""The columns of a real-time run's episodes.csv drawn in the period panel: the achieved control period's median and
99th percentile over each episode."""

# A study names its runs <variant>-seedNN (reproduce, sweep) or <task>__<variant>__seedNN (study).
_SEEDED_NAME = re.compile(r"(?P<variant>.+?)(?:-|__)seed\d+")


@dataclass(frozen=True)
class RunCurve:
    """One run's episodes (and evaluations, where it has them) as arrays, one entry per episode."""

    name: str
    episode: np.ndarray
    returns: np.ndarray
    total_steps: np.ndarray
    wall_time: np.ndarray
    """Seconds of training when each episode ended (episodes.csv's per-episode wall_seconds, summed)."""
    evaluation_steps: np.ndarray | None = None
    evaluation_returns: np.ndarray | None = None
    period_median_ms: np.ndarray | None = None
    """A real-time run's achieved control period per episode, median and p99 (None for other runs)."""
    period_p99_ms: np.ndarray | None = None
    target_period_ms: float | None = None

    def x(self, axis: XAxis) -> np.ndarray:
        """Where each episode ends on ``axis``."""
        return {"episodes": self.episode, "steps": self.total_steps, "time": self.wall_time}[axis]

    def evaluation_x(self, axis: XAxis) -> np.ndarray:
        """Where each evaluation lies on ``axis``: evaluations are made at a training step, placed between the
        episodes that ended around it."""
        assert self.evaluation_steps is not None
        return np.asarray(np.interp(self.evaluation_steps, np.insert(self.total_steps, 0, 0.0),
                                    np.insert(self.x(axis), 0, 0.0)))

    def running_mean(self, window: int) -> np.ndarray:
        """The mean return of each episode and the up to ``window - 1`` before it."""
        ends = np.arange(1, len(self.returns) + 1)
        counts = np.minimum(ends, window)
        sums = np.insert(np.cumsum(self.returns), 0, 0.0)
        return np.asarray((sums[ends] - sums[ends - counts]) / counts)


def read_run(path: Path) -> RunCurve:
    """The curves of the run folder ``path``; ConfigError where it has no episodes.csv or no episode in it."""
    if not (path / "episodes.csv").is_file():
        raise ConfigError(f"{path}: no episodes.csv, so not a run folder (nor a study's folder: no runs/ in it)")
    realtime = _header(path / "episodes.csv").issuperset(PERIOD_COLUMNS)
    columns = ("episode", "return", "total_steps", "wall_seconds", *(PERIOD_COLUMNS if realtime else ()))
    episodes = _read_table(path / "episodes.csv", columns)
    evaluations = (_read_table(path / EVALUATIONS_FILE, EVALUATION_COLUMNS)
                   if (path / EVALUATIONS_FILE).is_file() else None)
    return RunCurve(path.name, episodes["episode"], episodes["return"], episodes["total_steps"],
                    np.cumsum(episodes["wall_seconds"]),
                    evaluations["total_steps"] if evaluations else None,
                    evaluations["mean_return"] if evaluations else None,
                    episodes["period_median_ms"] if realtime else None,
                    episodes["period_p99_ms"] if realtime else None,
                    _target_period_ms(path) if realtime else None)


def _header(path: Path) -> set[str]:
    with path.open(newline="") as handle:
        return set(next(csv.reader(handle), []))


def _target_period_ms(run: Path) -> float | None:
    """The run's real-time period from its config.json, in ms (None where it cannot be read)."""
    try:
        period = json.loads((run / "config.json").read_text()).get("realtime")
    except (OSError, ValueError):
        return None
    return 1e3 * float(period) if isinstance(period, int | float) else None


def plot_runs(paths: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], *, x: XAxis = "episodes",
              window: int = RUNNING_MEAN_EPISODES) -> None:
    """:func:`learning_curves` written to ``out`` (PNG, or any format matplotlib writes, by its suffix), atomically.

    Everything is read and checked before anything is written: ConfigError as for learning_curves, or for a
    suffix matplotlib cannot write.
    """
    target = Path(out)
    file_format = target.suffix.lower().lstrip(".")
    if file_format not in _figure().canvas.get_supported_filetypes():
        raise ConfigError(f"--out {target}: matplotlib cannot write {target.suffix or 'a file without a suffix'}; "
                          "name a .png file (or .pdf, .svg)")
    image = io.BytesIO()
    learning_curves(paths, x=x, window=window).savefig(image, format=file_format)
    atomic_write(target, lambda handle: handle.write(image.getbuffer()))


def learning_curves(paths: Sequence[str | os.PathLike[str]], *, x: XAxis = "episodes",
                    window: int = RUNNING_MEAN_EPISODES) -> Figure:
    """The runs and studies in ``paths``, in that order, drawn into one figure of FIGURE_INCHES at DPI.

    ConfigError for an unknown ``x``, a window below 1, or a path that is neither a run folder nor a study's
    folder (or holds no complete episode).
    """
    if x not in X_AXES:
        raise ConfigError(f"--x: unknown {x!r}; choose from {', '.join(X_AXES)}")
    if window < 1:
        raise ConfigError(f"--window must be positive, got {window}")
    if not paths:
        raise ConfigError("nothing to plot: give at least one run or study folder")
    inputs = [Path(path) for path in paths]
    read = [(path, read_study(path) if (path / "runs").is_dir() else read_run(path)) for path in inputs]
    figure = _figure()
    realtime = any(run.period_p99_ms is not None for _, content in read
                   for run in ([content] if isinstance(content, RunCurve) else
                               [seed for seeds in content.values() for seed in seeds]))
    if realtime:
        axes, period_axes = figure.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    else:
        axes, period_axes = figure.subplots(), None
    rng = np.random.default_rng(0)
    for path, content in read:
        if isinstance(content, RunCurve):
            color = _draw_run(axes, content, x, window)
            if period_axes is not None:
                _draw_period(period_axes, content, x, color, content.name)
            continue
        for variant, seeds in content.items():
            label = variant if len(inputs) == 1 else f"{path.name}: {variant}"
            color = _draw_variant(axes, label, seeds, x, window, rng)
            if period_axes is not None:
                for index, seed in enumerate(seeds):
                    _draw_period(period_axes, seed, x, color, label if index == 0 else None)
    title = f"Return per episode (faint) and its running mean over {window} episodes"
    if any(not isinstance(content, RunCurve) for _, content in read):
        title += "\nstudies: mean over seeds of the running means, band: its 95% bootstrap interval over seeds"
    axes.set_title(title, fontsize=10)
    axes.set_ylabel("return")
    axes.grid(alpha=0.3)
    axes.legend(loc="best", fontsize=8)  # named: a default "best" warns when placing it takes over 1 s
    if period_axes is not None:
        period_axes.set_ylabel("period (ms)")
        period_axes.set_title("achieved control period per episode: median (solid), p99 (dotted); target dashed",
                              fontsize=9)
        period_axes.grid(alpha=0.3)
    (period_axes if period_axes is not None else axes).set_xlabel(X_LABELS[x])
    figure.tight_layout()
    return figure


def read_study(root: Path) -> dict[str, list[RunCurve]]:
    """The runs in the study folder ``root`` (in its runs/) that have episodes, by variant: a run's name without
    its seed (``ddpg-seed03`` is ddpg's, ``Hopper-v5__td3__seed01`` is Hopper-v5__td3's), in name order."""
    variants: dict[str, list[RunCurve]] = {}
    for path in sorted((root / "runs").iterdir()):
        if (path / "episodes.csv").is_file():
            match = _SEEDED_NAME.fullmatch(path.name)
            variants.setdefault(match["variant"] if match else path.name, []).append(read_run(path))
    if not variants:
        raise ConfigError(f"{root}: its runs/ holds no run with an episodes.csv")
    return variants


def _figure() -> Figure:
    from matplotlib.figure import Figure

    # A Figure of its own, not pyplot's: it draws with Agg whatever backend the caller's process has chosen,
    # and leaves pyplot's global state alone.
    return Figure(figsize=FIGURE_INCHES, dpi=DPI)


def _hex(color: object) -> str:
    from matplotlib.colors import to_hex

    return to_hex(color)  # type: ignore[arg-type]


def _draw_period(axes: Axes, run: RunCurve, x: XAxis, color: str, label: str | None) -> None:
    if run.period_median_ms is None or run.period_p99_ms is None:
        return  # a run of another kind beside real-time ones
    positions = run.x(x)
    axes.plot(positions, run.period_median_ms, color=color, linewidth=1.2, label=label)
    axes.plot(positions, run.period_p99_ms, ":", color=color, linewidth=1.2)
    if run.target_period_ms is not None:
        axes.axhline(run.target_period_ms, color="0.4", linestyle="--", linewidth=0.8)


def _draw_run(axes: Axes, run: RunCurve, x: XAxis, window: int) -> str:
    # The running mean takes the next color of the axes' cycle; the run's other lines share it.
    positions = run.x(x)
    (line,) = axes.plot(positions, run.running_mean(window), linewidth=1.6, label=run.name)
    axes.plot(positions, run.returns, color=line.get_color(), alpha=0.25, linewidth=0.8)
    if run.evaluation_returns is not None:
        axes.plot(run.evaluation_x(x), run.evaluation_returns, "o--", color=line.get_color(), markersize=4,
                  linewidth=1.0, label=f"{run.name}: evaluation")
    return _hex(line.get_color())


def _draw_variant(axes: Axes, label: str, seeds: list[RunCurve], x: XAxis, window: int,
                  rng: np.random.Generator) -> str:
    start = max(float(run.x(x)[0]) for run in seeds)
    end = min(float(run.x(x)[-1]) for run in seeds)
    if start > end:
        raise ConfigError(f"{label}: its seeds' runs share no stretch of {X_LABELS[x]} to draw them over")
    grid = np.linspace(start, end, GRID_POINTS)
    if x == "episodes":
        grid = np.unique(grid.round())
    # Per seed, on each grid position, the running mean of the latest episode that had ended there.
    curves = np.array([run.running_mean(window)[np.searchsorted(run.x(x), grid, side="right") - 1]
                       for run in seeds])
    (line,) = axes.plot(grid, curves.mean(axis=0), linewidth=1.6,
                        label=f"{label} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})")
    color = line.get_color()
    if len(seeds) > 1:
        band = np.array([bootstrap_interval(column[:, None], lambda values: np.asarray(values.mean(axis=(-2, -1))),
                                            rng) for column in curves.T])
        axes.fill_between(grid, band[:, 0], band[:, 1], color=color, alpha=0.2)
    evaluated = [run for run in seeds if run.evaluation_returns is not None]
    if evaluated:
        count = min(len(run.evaluation_x(x)) for run in evaluated)
        positions = np.mean([run.evaluation_x(x)[:count] for run in evaluated], axis=0)
        returns = np.mean([np.asarray(run.evaluation_returns)[:count] for run in evaluated], axis=0)
        axes.plot(positions, returns, "o--", color=color, markersize=4, linewidth=1.0,
                  label=f"{label}: evaluation (mean over {len(evaluated)} seeds)")
    return _hex(color)


def _read_table(path: Path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """``columns`` of the CSV file ``path`` as float arrays. The last line may be torn (a run still writing it)
    and is then left out; ConfigError for a missing column, any other line that is not numbers, or no rows."""
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [column for column in columns if column not in (reader.fieldnames or ())]
        if missing:
            raise ConfigError(f"{path}: no column {', '.join(missing)} (its columns: "
                              f"{', '.join(reader.fieldnames or ()) or 'none'})")
        rows = list(reader)
    values: list[list[float]] = []
    for index, row in enumerate(rows):
        try:
            values.append([float(row[column]) for column in columns])
        except (TypeError, ValueError):  # a cell missing (None) or not a number
            if index == len(rows) - 1:
                break
            raise ConfigError(f"{path}, line {index + 2}: not a row of numbers; the file was edited or "
                              "damaged") from None
    if not values:
        raise ConfigError(f"{path} has no complete row yet")
    table = np.array(values).T
    return {column: table[index] for index, column in enumerate(columns)}
