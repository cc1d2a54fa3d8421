"""Many training runs in parallel worker processes, resumable: what reproduce and sweep run on.

Each run is an ordinary run folder ``<root>/runs/<name>`` made by :func:`train`.
A finished run is never recomputed; an interrupted one continues from its last
checkpoint; so a study can be built up over several invocations.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queue_module
import sys
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .checkpoint import latest_checkpoint
from .config import Config
from .train import train

__all__ = ["RunSpec", "StudyError", "episodes_recorded", "is_finished", "run_path", "run_study"]


@dataclass(frozen=True)
class RunSpec:
    """One training run of a study: its folder name and its settings."""

    name: str
    config: Config


class StudyError(RuntimeError):
    """Some runs of a study failed; the others finished."""


def run_path(root: Path, name: str) -> Path:
    return root / "runs" / name


def is_finished(path: Path, config: Config) -> bool:
    """Whether the run in ``path`` did all of ``config.episodes``."""
    checkpoint = latest_checkpoint(path / "checkpoints")
    return (checkpoint is not None and checkpoint.name == f"episode-{config.episodes:06d}"
            and episodes_recorded(path) == config.episodes)


def episodes_recorded(path: Path) -> int:
    csv_path = path / "episodes.csv"
    if not csv_path.exists():
        return 0
    with csv_path.open() as handle:
        return max(sum(1 for _ in handle) - 1, 0)


def run_study(specs: list[RunSpec], root: Path, *, workers: int, progress: bool | None = None) -> None:
    """Run every spec not finished yet, ``workers`` at a time, each with one torch thread.

    Raises StudyError listing the runs that failed (after the others finish).
    """
    if workers < 1:
        raise ValueError(f"workers must be positive, got {workers}")
    pending = [spec for spec in specs if not is_finished(run_path(root, spec.name), spec.config)]
    total = sum(spec.config.episodes for spec in specs)
    done = {spec.name: min(episodes_recorded(run_path(root, spec.name)), spec.config.episodes) for spec in specs}
    display = _StudyProgress(total, sum(done.values()), len(specs) - len(pending), len(specs),
                             enabled=sys.stderr.isatty() if progress is None else progress)
    display.show()
    if not pending:
        return
    # Worker processes each run one single-threaded training; keep numpy's
    # BLAS from starting threads of its own on top.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    context = multiprocessing.get_context("spawn")
    failures: list[str] = []
    with context.Manager() as manager:
        events = manager.Queue()
        listener = threading.Thread(target=_listen, args=(events, done, display), daemon=True)
        listener.start()
        with ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=context) as pool:
            futures: dict[Future[None], RunSpec] = {
                pool.submit(_run_one, spec, str(run_path(root, spec.name)), events): spec for spec in pending}
            for future in as_completed(futures):
                spec = futures[future]
                try:
                    future.result()
                    display.finished_run(spec.name)
                except Exception as error:  # a failed run must not stop the others
                    failures.append(f"{spec.name}: {type(error).__name__}: {error}")
        events.put(None)
        listener.join()
    display.close()
    if failures:
        raise StudyError(f"{len(failures)} run(s) failed:\n" + "\n".join(failures))


def _run_one(spec: RunSpec, path: str, events: Any) -> None:
    def report(record: dict[str, float]) -> None:
        events.put((spec.name, int(record["episode"])))

    # resume=True continues from the last checkpoint, or starts afresh without one.
    train(spec.config, out=path, resume=True, progress=False, on_episode=report)


def _listen(events: Any, done: dict[str, int], display: _StudyProgress) -> None:
    while True:
        try:
            event = events.get(timeout=1.0)
        except queue_module.Empty:
            continue
        if event is None:
            return
        name, episode = event
        display.add_episodes(episode - done[name])
        done[name] = episode


class _StudyProgress:
    """Runs done / total, episodes done / total, and an estimate of the time left."""

    def __init__(self, total_episodes: int, episodes_done: int, runs_done: int, runs: int, *, enabled: bool) -> None:
        self.total_episodes, self.episodes_done = total_episodes, episodes_done
        self.runs_done, self.runs = runs_done, runs
        self.enabled = enabled
        self._started = time.monotonic()
        self._episodes_at_start = episodes_done
        self._lock = threading.Lock()

    def add_episodes(self, count: int) -> None:
        with self._lock:
            self.episodes_done += count
        self.show()

    def finished_run(self, name: str) -> None:
        with self._lock:
            self.runs_done += 1
        if self.enabled:
            self.show()
        else:  # a log gets one line per finished run
            sys.stderr.write(f"finished {name}: {self._status()}\n")
            sys.stderr.flush()

    def show(self) -> None:
        if self.enabled:
            sys.stderr.write(f"\r{self._status()}   ")
            sys.stderr.flush()

    def _status(self) -> str:
        elapsed = time.monotonic() - self._started
        new = self.episodes_done - self._episodes_at_start
        left = self.total_episodes - self.episodes_done
        eta = _duration(left * elapsed / new) if new > 0 else "?"
        return (f"runs {self.runs_done}/{self.runs}  episodes {self.episodes_done}/{self.total_episodes}"
                f"  elapsed {_duration(elapsed)}  left ~{eta}")

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _duration(seconds: float) -> str:
    minutes, seconds = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"
