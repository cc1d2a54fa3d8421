"""A run's folder: config.json, episodes.csv, checkpoints/ and (optionally) TensorBoard scalars."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from ._files import atomic_write
from ._lock import release, try_lock
from .checkpoint import Checkpoint, CheckpointError, CheckpointHeader, set_aside_after
from .config import Config, ConfigError, settings
from .errors import RunError

if TYPE_CHECKING:
    from .agent import Agent

_log = logging.getLogger("pe_ddpg")

__all__ = [
    "DISTRIBUTED_COLUMNS",
    "EPISODE_COLUMNS",
    "EVALUATION_COLUMNS",
    "REALTIME_COLUMNS",
    "RESUMABLE_CHANGES",
    "EpisodeCallback",
    "RunFolder",
    "TrainResult",
    "default_run_path",
    "episode_columns",
    "require_folder_path",
    "require_resumable",
    "resume_refusal",
    "saved_config",
]

EPISODE_COLUMNS = ("episode", "return", "steps", "total_steps", "wall_seconds", "td_abs_sum", "td_abs_std",
                   "critic_loss", "actor_loss", "beta")
# A distributed run adds these after the others, so that every reader of the
# columns above reads its episodes.csv unchanged: the actor that ran the
# episode, the learner's updates when the episode came in, and the samples per
# inserted transition achieved by then.
DISTRIBUTED_COLUMNS = ("actor", "updates", "samples_per_insert")
# A real-time run adds these: its achieved control period (median, p99 and max, in milliseconds), the p99 of
# |achieved - target| (what the period's bar is on), late steps per 1,000 and the learner's updates per second,
# each over the episode; then the scheduling the control loop's thread ran it under, as the kernel reported it: its
# real-time priority (0: normal scheduling) and whether the memory was locked (1) or not (0).
REALTIME_COLUMNS = ("period_median_ms", "period_p99_ms", "period_max_ms", "period_error_p99_ms", "late_per_1000",
                    "updates_per_second", "rt_priority", "memory_locked")
# evaluations.csv: one row per evaluation, after the episode that ended at total_steps.
EVALUATION_COLUMNS = ("episode", "total_steps", "mean_return", "std_return", "min_return", "max_return")

# Settings that may differ between a checkpoint and the run that resumes it (each setting says whether it may:
# pe_ddpg.config.Setting.resumable).
RESUMABLE_CHANGES = frozenset(name for name, info in settings().items() if info.resumable)


EpisodeCallback = Callable[[dict[str, float]], "bool | None"]
"""``on_episode`` of pe_ddpg.train: called with each episode's row; False ends the run there."""


@dataclass
class TrainResult:
    """A finished (or stopped) run."""

    run_dir: Path
    config: Config
    agent: Agent
    episodes: list[dict[str, float]]
    """One row per episode, as in episodes.csv."""
    metrics: dict[str, float] = field(default_factory=dict)
    """Totals of a distributed run (the learner's updates, the achieved samples per insert) or of a real-time run
    (its achieved period, late steps and the learner's updates per second); empty otherwise."""

    @property
    def returns(self) -> list[float]:
        return [row["return"] for row in self.episodes]


def _remove_made(path: Path, created: Path | None, lock: IO[bytes] | None) -> None:
    """Remove the run folder ``path`` if making it created it, and the parents made with it (up to ``created``)
    while they are empty: other runs may have made their folders in them since. Without it, the lock file only.
    Then release the lock: removed while still held, no other process holds that file (see _hold_lock). Windows
    removes no file that is open, so there the lock is released first, and a lock file that another run has taken
    meanwhile stays."""
    if lock is not None and sys.platform == "win32":
        release(lock)
        lock = None
    if created is None:
        with contextlib.suppress(PermissionError):  # Windows: another run holds it now
            (path / ".lock").unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)
        for parent in path.parents:
            if parent == created.parent:
                break
            try:
                parent.rmdir()
            except OSError:  # not empty: another run's folder is in it
                break
    if lock is not None:
        release(lock)


def _hold_lock(folder: Path) -> IO[bytes] | None:
    """An exclusive lock on the run in ``folder`` (its .lock file), held while the returned file is open; ConfigError
    when another process holds it: two processes writing one run would interleave their rows and prune each other's
    checkpoints. None on a file system without locks (with a warning): the run is then not locked."""
    lock_file = folder / ".lock"
    while True:
        handle = lock_file.open("ab")
        try:
            locked = try_lock(handle)
        except OSError as error:  # ENOLCK, EOPNOTSUPP: NFS without a lock daemon, some FUSE file systems
            handle.close()
            _log.warning("cannot lock %s (%s); the run goes on unlocked", folder, error.strerror or error)
            return None
        if not locked:
            handle.close()
            raise RunError(f"{folder} is in use: another process is writing this run")
        # A holder that discards its run removes the file before letting go: a lock won on a removed file is
        # no lock on the run, so take the new file's.
        try:
            if os.fstat(handle.fileno()).st_ino == lock_file.stat().st_ino:
                return handle
        except FileNotFoundError:
            pass
        release(handle)


def saved_config(path: Path) -> Config | None:
    """The settings of the run in the folder ``path`` (its config.json); None where there is none of ours."""
    try:
        return Config.from_dict(json.loads((path / "config.json").read_text()))
    except (OSError, ValueError, TypeError):  # no run there, or not one of ours
        return None


def require_resumable(path: Path, requested: Config, checkpoint: Checkpoint | None) -> None:
    """CheckpointError unless a run with ``requested`` may continue the run in the folder ``path`` from
    ``checkpoint``, its newest intact one (see :func:`resume_refusal`)."""
    reason = resume_refusal(path, requested, checkpoint)
    if reason is not None:
        raise CheckpointError(reason)


def resume_refusal(path: Path, requested: Config, checkpoint: Checkpoint | CheckpointHeader | None) -> str | None:
    """Why a run with ``requested`` may not continue the run in the folder ``path``; None when it may.

    From ``checkpoint``: the run that wrote it and ``requested`` must be one run (only RESUMABLE_CHANGES may
    differ), and the checkpoint must not lie past ``requested``'s budget. Without a checkpoint every episode is
    done again from the start, replacing episodes.csv: refused where the folder holds a run that computes other
    episodes (another setting or budget), so that a changed setting never writes over results (committed runs
    carry no checkpoints), or a config.json that cannot be read.
    """
    if checkpoint is not None:
        incompatible = _incompatibility(checkpoint.config, requested)
        if incompatible is not None:
            return f"cannot resume from {checkpoint.path}: it was made with {incompatible}"
        by_steps = requested.steps is not None
        done = checkpoint.total_steps if by_steps else checkpoint.episodes_done
        budget = requested.steps if requested.steps is not None else requested.episodes
        unit = "steps" if by_steps else "episodes"
        return (f"cannot resume from {checkpoint.path}: the run is {done} {unit} in, past this run's budget of "
                f"{budget} {unit}") if done > budget else None
    if not (path / "config.json").exists():
        return None
    saved = saved_config(path)
    if saved is None:
        return f"cannot resume {path}: its config.json cannot be read, so whose run it holds is unknown"
    differences = requested.computed_differences(saved)
    if not differences:
        return None
    made = ", ".join(f"{key}={getattr(saved, key)!r} (this run: {getattr(requested, key)!r})" for key in differences)
    return f"cannot resume {path}: it holds a run made with {made} and no checkpoint to go on from"


def _incompatibility(saved: Config, requested: Config) -> str | None:
    """The settings, beyond RESUMABLE_CHANGES, in which the run of ``saved`` and ``requested`` differ; None if none."""
    differences = [f"{key}={value!r} (this run: {getattr(requested, key)!r})"
                   for key, value in saved.to_dict().items()
                   if key not in RESUMABLE_CHANGES and value != getattr(requested, key)]
    if (saved.actors is None) != (requested.actors is None):
        differences.append(f"actors={saved.actors!r} (this run: {requested.actors!r}): a single-process run and "
                           "a distributed one keep their replay differently")
    return ", ".join(differences) if differences else None


def episode_columns(config: Config) -> tuple[str, ...]:
    """The columns of a run's episodes.csv."""
    if config.actors is not None:
        return EPISODE_COLUMNS + DISTRIBUTED_COLUMNS
    return EPISODE_COLUMNS if config.realtime is None else EPISODE_COLUMNS + REALTIME_COLUMNS


def default_run_path(config: Config) -> Path:
    """runs/<env>__<algo>__seed<seed>__<date-time>, as CleanRL names its runs."""
    env = config.env_id.replace("/", "-")
    return Path("runs") / f"{env}__{config.algo}__seed{config.seed}__{time.strftime('%Y%m%d-%H%M%S')}"


class RunFolder:
    """Writes a run's outputs as it goes, so that an interrupted run keeps what it did."""

    def __init__(self, path: Path, config: Config, created: Path | None = None, lock: IO[bytes] | None = None) -> None:
        self.path = path
        self._lock = lock
        # The topmost folder that making this run folder created (None: it was there), for discard().
        self.created = created
        self.checkpoints = path / "checkpoints"
        self.columns = episode_columns(config)
        self._csv_path = path / "episodes.csv"
        self._evaluations_path = path / "evaluations.csv"
        self.returns: list[float] = []
        self._tensorboard: Any = _summary_writer(path / "tensorboard") if config.tensorboard else None

    @classmethod
    def create(cls, path: Path, config: Config, *, resume: bool, episodes_done: int = 0) -> RunFolder:
        """The run folder at ``path``, with config.json written; on resume, episodes.csv cut to ``episodes_done``
        and the checkpoints after it set aside.

        Everything that can refuse is checked before anything is written.
        """
        if config.tensorboard:
            _summary_writer(None)  # fails before anything is written when tensorboard is missing
        csv_path = path / "episodes.csv"
        if not resume and (csv_path.exists() or (path / "checkpoints").exists()):
            raise ConfigError(f"{path} already holds a run: resume it, or choose another output folder")
        require_folder_path(path)
        # Only the rows up to the checkpoint are read: the rest is done again, torn last line included.
        rows = _read_rows(csv_path, limit=episodes_done) if resume and csv_path.exists() else []
        if len(rows) < episodes_done:
            raise RunError(f"cannot resume {path}: its newest intact checkpoint was written after episode "
                              f"{episodes_done}, but episodes.csv records only {len(rows)} episode(s); "
                              "episodes.csv was cut or replaced, so this run cannot continue")
        created = _first_missing(path)
        path.mkdir(parents=True, exist_ok=True)
        # Refused, a folder made just now is left: the process that holds its lock made it too.
        lock = _hold_lock(path)
        try:
            folder = cls(path, config, created, lock)
        except BaseException:
            _remove_made(path, created, lock)
            raise
        try:
            config_text = json.dumps(config.to_dict(), indent=2).encode()
            atomic_write(path / "config.json", lambda handle: handle.write(config_text))
            folder._rewrite(rows[:episodes_done])
            if resume and folder._evaluations_path.exists():  # the evaluations after the checkpoint are done again
                evaluations = [row for row in _read_rows(folder._evaluations_path) if row["episode"] <= episodes_done]
                _write_rows(folder._evaluations_path, EVALUATION_COLUMNS, evaluations)
            if resume:
                set_aside_after(folder.checkpoints, episodes_done)
        except BaseException:
            folder.discard()
            raise
        folder.returns = [row["return"] for row in rows[:episodes_done]]
        return folder

    def discard(self) -> None:
        """Remove what making this folder created (only its lock file, when the folder was there before)."""
        if self._tensorboard is not None:
            self._tensorboard.close()
        _remove_made(self.path, self.created, self._lock)
        self._lock = None

    def append_episode(self, record: dict[str, float]) -> None:
        with self._csv_path.open("a", newline="") as handle:
            csv.writer(handle).writerow([_format(record[column]) for column in self.columns])
        self.returns.append(float(record["return"]))
        if self._tensorboard is not None:
            for column in self.columns[1:]:
                self._tensorboard.add_scalar(f"episode/{column}", record[column], int(record["episode"]))

    def read_episodes(self) -> list[dict[str, float]]:
        return _read_rows(self._csv_path)

    def append_evaluation(self, record: dict[str, float]) -> None:
        """One row of evaluations.csv (written with its header the first time)."""
        if not self._evaluations_path.exists():
            _write_rows(self._evaluations_path, EVALUATION_COLUMNS, [])
        with self._evaluations_path.open("a", newline="") as handle:
            csv.writer(handle).writerow([_format(record[column]) for column in EVALUATION_COLUMNS])
        if self._tensorboard is not None:
            self._tensorboard.add_scalar("evaluation/mean_return", record["mean_return"], int(record["total_steps"]))

    def read_evaluations(self) -> list[dict[str, float]]:
        return _read_rows(self._evaluations_path) if self._evaluations_path.exists() else []

    def close(self) -> None:
        if self._tensorboard is not None:
            self._tensorboard.close()
        if self._lock is not None:
            release(self._lock)
            self._lock = None

    def _rewrite(self, rows: list[dict[str, float]]) -> None:
        _write_rows(self._csv_path, self.columns, rows)


def _write_rows(path: Path, columns: tuple[str, ...], rows: list[dict[str, float]]) -> None:
    """A CSV file of ``rows`` under its header, written atomically."""
    def write(handle: Any) -> None:
        lines = [",".join(columns)]
        lines += [",".join(_format(row[column]) for column in columns) for row in rows]
        handle.write(("\n".join(lines) + "\n").encode())

    atomic_write(path, write)


def require_folder_path(path: Path) -> None:
    """ConfigError when ``path``, or the nearest of its parents that exists, is a file: no folder can be made there."""
    for folder in (path, *path.parents):
        if folder.exists():
            if not folder.is_dir():
                where = "is a file" if folder == path else f"lies under {folder}, which is a file"
                raise ConfigError(f"--out {path} {where}, not a folder")
            return


def _read_rows(csv_path: Path, limit: int | None = None) -> list[dict[str, float]]:
    """episodes.csv's rows (the first ``limit``); ConfigError naming the first line that is not one row of numbers
    under the header."""
    rows: list[dict[str, float]] = []
    with csv_path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        for row in reader:
            if limit is not None and len(rows) == limit:
                break
            try:
                rows.append({key: float(value) for key, value in row.items()})
            except (TypeError, ValueError):  # a cell missing (None), one too many (key None) or not a number
                raise RunError(f"{csv_path}, line {reader.line_num}: not a row of {len(reader.fieldnames or ())} "
                                  "numbers; the file was edited or damaged, so this run cannot be read") from None
    return rows


def _first_missing(path: Path) -> Path | None:
    """The topmost of ``path`` and its parents that does not exist yet (None: ``path`` exists)."""
    missing = None
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing = folder
    return missing


def _summary_writer(folder: Path | None) -> Any:
    """A TensorBoard writer into ``folder`` (None: only check that one can be made)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ConfigError("tensorboard=True needs the tensorboard package "
                          "(pip install 'pe-ddpg[tensorboard]')") from None
    return SummaryWriter(str(folder)) if folder is not None else None


def _format(value: float) -> str:
    if isinstance(value, int) or (isinstance(value, float) and value.is_integer() and abs(value) < 1e15):
        return str(int(value))
    return "nan" if math.isnan(value) else repr(float(value))
