"""A run's folder: config.json, episodes.csv, checkpoints/ and (optionally) TensorBoard scalars."""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

from ._files import atomic_write
from .config import Config, ConfigError

__all__ = ["EPISODE_COLUMNS", "RunFolder", "default_run_path"]

EPISODE_COLUMNS = ("episode", "return", "steps", "total_steps", "wall_seconds", "td_abs_sum", "td_abs_std",
                   "critic_loss", "actor_loss", "beta")


def default_run_path(config: Config) -> Path:
    """runs/<env>__<algo>__seed<seed>__<date-time>, as CleanRL names its runs."""
    env = config.env_id.replace("/", "-")
    return Path("runs") / f"{env}__{config.algo}__seed{config.seed}__{time.strftime('%Y%m%d-%H%M%S')}"


class RunFolder:
    """Writes a run's outputs as it goes, so that an interrupted run keeps what it did."""

    def __init__(self, path: Path, config: Config) -> None:
        self.path = path
        self.checkpoints = path / "checkpoints"
        self._csv_path = path / "episodes.csv"
        self.returns: list[float] = []
        self._tensorboard: Any = _summary_writer(path / "tensorboard") if config.tensorboard else None

    @classmethod
    def create(cls, out: str | Path | None, config: Config, *, resume: bool) -> RunFolder:
        path = Path(out) if out is not None else default_run_path(config)
        if config.tensorboard:
            _summary_writer(None)  # fails before anything is written when tensorboard is missing
        if not resume and ((path / "episodes.csv").exists() or (path / "checkpoints").exists()):
            raise ConfigError(f"{path} already holds a run: resume it, or choose another output folder")
        path.mkdir(parents=True, exist_ok=True)
        config_text = json.dumps(config.to_dict(), indent=2).encode()
        atomic_write(path / "config.json", lambda handle: handle.write(config_text))
        folder = cls(path, config)
        if not folder._csv_path.exists():
            folder._rewrite([])
        return folder

    def append_episode(self, record: dict[str, float]) -> None:
        with self._csv_path.open("a", newline="") as handle:
            csv.writer(handle).writerow([_format(record[column]) for column in EPISODE_COLUMNS])
        self.returns.append(float(record["return"]))
        if self._tensorboard is not None:
            for column in EPISODE_COLUMNS[1:]:
                self._tensorboard.add_scalar(f"episode/{column}", record[column], int(record["episode"]))

    def truncate_episodes(self, count: int) -> None:
        """Keep the first ``count`` episodes: those after the checkpoint being resumed are done again."""
        rows = self.read_episodes()
        if len(rows) < count:
            raise ConfigError(f"{self._csv_path} has {len(rows)} episodes, but the checkpoint {count}")
        self._rewrite(rows[:count])
        self.returns = [row["return"] for row in rows[:count]]

    def read_episodes(self) -> list[dict[str, float]]:
        with self._csv_path.open(newline="") as handle:
            return [{key: float(value) for key, value in row.items()} for row in csv.DictReader(handle)]

    def close(self) -> None:
        if self._tensorboard is not None:
            self._tensorboard.close()

    def _rewrite(self, rows: list[dict[str, float]]) -> None:
        def write(handle: Any) -> None:
            lines = [",".join(EPISODE_COLUMNS)]
            lines += [",".join(_format(row[column]) for column in EPISODE_COLUMNS) for row in rows]
            handle.write(("\n".join(lines) + "\n").encode())

        atomic_write(self._csv_path, write)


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
