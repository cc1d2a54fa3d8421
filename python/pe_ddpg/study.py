"""Many training runs in parallel worker processes, resumable: what reproduce and sweep run on.

Each run is an ordinary run folder ``<root>/runs/<name>`` made by :func:`train`.
A finished run is never recomputed; an interrupted one continues from its last
checkpoint; so a study can be built up over several invocations. With a Ray
address the runs are Ray tasks on that cluster instead of local processes
(the study folder must then be on a file system every node writes to).
"""

from __future__ import annotations

import contextlib
import csv
import logging
import multiprocessing
import os
import queue as queue_module
import signal
import threading
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .checkpoint import newest_header
from .config import Config, ConfigError
from .errors import RunError
from .progress import StudyProgress, progress_style
from .run_folder import resume_refusal, saved_config
from .training import train

__all__ = ["PUBLISHED_SETTINGS", "RunSpec", "StudyError", "comparison_specs", "episodes_recorded", "is_finished",
           "link_finished_runs", "run_path", "run_study", "steps_recorded", "variant_of"]


# Each prioritization's own published settings, which a comparison of them
# uses unless told otherwise: Schaul et al. (2016) for proportional (alpha 0.6,
# beta 0.4 -> 1) and rank-based (alpha 0.7, beta 0.5 -> 1) prioritization,
# Fujimoto et al. (2020) for LAP and PAL (alpha 0.4; no importance weights).
PUBLISHED_SETTINGS: dict[str, dict[str, float]] = {
    "proportional": {"alpha": 0.6, "beta_start": 0.4},
    "rank": {"alpha": 0.7, "beta_start": 0.5},
    "lap": {"alpha": 0.4},
    "pal": {"alpha": 0.4},
}


def comparison_specs(base: Config, tasks: list[str], algos: list[str], prioritizations: list[str], seeds: int,
                     fixed: frozenset[str] = frozenset()) -> list[RunSpec]:
    """One run per (task, variant, seed): a uniform algorithm is one variant, a PE- one a variant per
    prioritization, with that prioritization's PUBLISHED_SETTINGS except those named in ``fixed``.

    Seed by seed, every variant side by side, so that their wall times see the same load.
    """
    variants: list[tuple[str, dict[str, Any]]] = []
    for algo in algos:
        if not algo.startswith("pe-"):
            variants.append((algo, {"algo": algo}))
            continue
        for prioritization in prioritizations:
            published = {k: v for k, v in PUBLISHED_SETTINGS.get(prioritization, {}).items() if k not in fixed}
            variants.append((f"{algo}-{prioritization}", {"algo": algo, "prioritization": prioritization,
                                                          **published}))
    return [RunSpec(f"{task.replace('/', '-')}__{label}__seed{seed:02d}",
                    base.replace(env_id=task, seed=seed, **settings))
            for seed in range(seeds) for task in tasks for label, settings in variants]


def variant_of(spec: RunSpec) -> str:
    """The variant label of a comparison run (its name between the task and the seed)."""
    return spec.name.split("__")[1]

# Seconds between looks at a study's Ray tasks (how often its progress line can move).
_POLL_SECONDS = 1.0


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
    """Whether the run in ``path`` recorded all of ``config.episodes`` with settings that compute the same.

    episodes.csv decides, not the checkpoint: checkpoints are not committed with
    results, and a fresh clone must not redo the runs it holds.
    """
    saved = saved_config(path)
    if saved is None or saved.episodes != config.episodes or not config.computes_the_same_as(saved):
        return False
    if config.steps is not None:
        return saved.steps == config.steps and steps_recorded(path) >= config.steps
    return episodes_recorded(path) == config.episodes


def steps_recorded(path: Path) -> int:
    """The environment steps of the episodes in the run's episodes.csv."""
    csv_path = path / "episodes.csv"
    if not csv_path.exists():
        return 0
    with csv_path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    # A run still writing may have a torn last line (cells missing); the one before it is whole.
    for row in reversed(rows[-2:]):
        if None in row or None in row.values():
            continue
        try:
            return int(float(row["total_steps"]))
        except ValueError:
            continue
    return 0


def link_finished_runs(specs: list[RunSpec], root: Path, source: Path) -> list[str]:
    """Link each run of ``specs`` missing from ``root`` to the same-named run of study ``source``, where that one
    is finished with settings that compute the same; return the names linked.

    The link is relative, so the two studies can be moved (or committed) together.
    """
    linked = []
    for spec in specs:
        target, candidate = run_path(root, spec.name), run_path(source, spec.name)
        if target.exists() or target.is_symlink() or not is_finished(candidate, spec.config):
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.symlink_to(os.path.relpath(candidate, target.parent), target_is_directory=True)
        linked.append(spec.name)
    return linked


def episodes_recorded(path: Path) -> int:
    csv_path = path / "episodes.csv"
    if not csv_path.exists():
        return 0
    with csv_path.open() as handle:
        return max(sum(1 for _ in handle) - 1, 0)


def run_study(specs: list[RunSpec], root: Path, *, workers: int, progress: bool | None = None,
              ray_address: str | None = None) -> None:
    """Run every spec not finished yet, ``workers`` at a time, each with one torch thread.

    ray_address: run them as Ray tasks on that cluster instead, one per CPU it has ("auto", host:port,
        ray://host:port); a task that dies with its worker or node is run again, from its last checkpoint.
    Raises StudyError listing the runs that failed (after the others finish); ConfigError, before any run
    starts, for two runs of one name or a run that train could not resume (pe_ddpg.run_folder.resume_refusal: a run
    folder holding a run of other settings would be written over, or two runs mixed in one).
    """
    if workers < 1:
        raise ValueError(f"workers must be positive, got {workers}")
    names = [spec.name for spec in specs]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ConfigError(f"the study has two runs named {repeated[0]} (a task, algorithm or prioritization given "
                          "twice?)")
    pending = [spec for spec in specs if not is_finished(run_path(root, spec.name), spec.config)]
    # What train(resume=True) would refuse, for every run to do, before any starts (from checkpoints' headers);
    # and a run to do that is a link (--reuse) to another study's run, which it would change.
    refusals = [f"{run_path(root, spec.name)} links to another study's run, which this one would change"
                for spec in pending if run_path(root, spec.name).is_symlink()]
    refusals += [reason for spec in pending
                 if (reason := resume_refusal(run_path(root, spec.name), spec.config,
                                              newest_header(run_path(root, spec.name) / "checkpoints"))) is not None]
    if refusals:
        more = f" (and {len(refusals) - 1} more)" if len(refusals) > 1 else ""
        raise ConfigError(f"{refusals[0]}{more}; choose another --out, or remove those runs to do them again")
    if ray_address is not None:
        from .distributed import import_ray

        import_ray("--ray-address")  # a missing extra is refused before anything is made
    # Made here, not by the first run: a run that fails before its first episode removes the folders it made.
    (root / "runs").mkdir(parents=True, exist_ok=True)
    done = {spec.name: _progress(spec, run_path(root, spec.name)) for spec in specs}
    display = StudyProgress(sum(_budget(spec) for spec in specs), sum(done.values()), len(specs) - len(pending),
                            len(specs), style=progress_style(progress),
                            unit="steps" if all(spec.config.steps for spec in specs) else "episodes")
    display.show()
    if not pending:
        return
    if ray_address is not None:
        failures = _run_on_ray(pending, root, ray_address, done, display)
    else:
        failures = _run_locally(pending, root, workers, done, display)
    display.close()
    if failures:
        raise StudyError(f"{len(failures)} run(s) did not finish:\n" + "\n".join(failures))


def _budget(spec: RunSpec) -> int:
    """What a run has to do: its environment steps on a step budget, its episodes otherwise."""
    return spec.config.steps if spec.config.steps is not None else spec.config.episodes


def _progress(spec: RunSpec, path: Path) -> int:
    """How much of its budget a run has done, from its episodes.csv."""
    recorded = steps_recorded(path) if spec.config.steps is not None else episodes_recorded(path)
    return min(recorded, _budget(spec))


def _run_locally(pending: list[RunSpec], root: Path, workers: int, done: dict[str, int],
                 display: StudyProgress) -> list[str]:
    """Each pending run in a worker process of a local pool; progress through a queue. The failures."""
    # Worker processes each run one single-threaded training; keep numpy's
    # BLAS from starting threads of its own on top.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    context = multiprocessing.get_context("spawn")
    try:
        return _run_in_pool(context, pending, root, workers, done, display)
    except BaseException:
        # What the pool's own cleanup cannot reach: a manager interrupted while it started, before the with
        # statement that stops it; a worker interrupted as it was being started, before the pool recorded it.
        left = multiprocessing.active_children()
        for process in left:
            process.terminate()
        for process in left:
            process.join(timeout=30)
        raise


def _run_in_pool(context: multiprocessing.context.SpawnContext, pending: list[RunSpec], root: Path, workers: int,
                 done: dict[str, int], display: StudyProgress) -> list[str]:
    """_run_locally's pool, with the manager whose queue carries the workers' progress. The failures."""
    failures: list[str] = []
    with context.Manager() as manager:
        events = manager.Queue()
        listener = threading.Thread(target=_listen, args=(events, done, display), daemon=True)
        listener.start()
        pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=context,
                                   initializer=_leave_interrupts_to_the_study)
        try:
            futures: dict[Future[None], RunSpec] = {
                pool.submit(_run_one, spec, str(run_path(root, spec.name)), events): spec for spec in pending}
            for future in as_completed(futures):
                spec = futures[future]
                try:
                    future.result()
                    display.finished_run(spec.name)
                except BrokenProcessPool:
                    # A worker was killed (the out-of-memory killer, a signal): the pool ends every run it had,
                    # the ones not yet started included, with this one exception. Rerunning resumes them.
                    failures.append(f"{spec.name}: not finished: a worker process of the study ended abruptly "
                                    "(killed, out of memory?); run the study again to resume it")
                except Exception as error:  # a failed run must not stop the others
                    failures.append(f"{spec.name}: {type(error).__name__}: {error}")
        except BaseException:
            # Interrupted (Ctrl-C): no queued run may start, and the running ones end now, each to resume from
            # its last checkpoint; the executor has no public way to end its workers, so they are terminated here.
            workers_running = list((pool._processes or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for process in workers_running:
                process.terminate()
            for process in workers_running:
                process.join(timeout=30)
            raise
        else:
            pool.shutdown()
        finally:
            # The listener ends before the manager that serves its queue (should that be gone, so is the queue).
            with contextlib.suppress(OSError, EOFError):
                events.put(None)
            listener.join(timeout=30)
    return failures


def _leave_interrupts_to_the_study() -> None:
    """A worker ignores Ctrl-C, which the terminal sends to every process of the study: the study's process
    cancels the queue and terminates the workers (a half-finished run resumes from its last checkpoint)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_one(spec: RunSpec, path: str, events: Any) -> None:
    def report(record: dict[str, float]) -> None:
        done = record["total_steps"] if spec.config.steps is not None else record["episode"]
        events.put((spec.name, min(int(done), _budget(spec))))

    # resume=True continues from the last checkpoint, or starts afresh without one.
    train(spec.config, out=path, resume=True, progress=False, on_episode=report)


def _run_on_ray(pending: list[RunSpec], root: Path, address: str, done: dict[str, int],
                display: StudyProgress) -> list[str]:
    """Each pending run as a Ray task; progress from the episodes.csv files as they grow. The failures."""
    from .distributed import import_ray, init_ray

    ray = import_ray("--ray-address")
    connected = not ray.is_initialized()
    if connected:
        try:
            init_ray(ray, address=address, log_to_driver=False, logging_level=logging.WARNING,
                     configure_logging=False)
        except (ConnectionError, ValueError, RuntimeError) as error:
            raise RunError(f"cannot connect to the Ray cluster at {address!r}: {error}") from None
    # One CPU each, as a local worker; retried (resuming) if its worker or node dies; spread over the nodes
    # (Ray's default fills one node first), so that a node lost takes as few runs as it can.
    task = ray.remote(num_cpus=1, max_retries=3, scheduling_strategy="SPREAD")(_run_task)
    running = {task.remote(spec, str(run_path(root, spec.name))): spec for spec in pending}
    failures: list[str] = []
    try:
        while running:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=_POLL_SECONDS)
            for ref in ready:
                spec = running.pop(ref)
                try:
                    ray.get(ref, timeout=_POLL_SECONDS)
                    display.finished_run(spec.name)
                except ray.exceptions.RayError as error:  # a failed run must not stop the others
                    cause = error.cause if isinstance(error, ray.exceptions.RayTaskError) else error
                    last_line = (str(cause).strip().splitlines() or [repr(cause)])[-1]
                    failures.append(f"{spec.name}: {type(cause).__name__}: {last_line}")
            for spec in running.values():
                recorded = _progress(spec, run_path(root, spec.name))
                if recorded > done[spec.name]:
                    display.add(recorded - done[spec.name])
                    done[spec.name] = recorded
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
        if connected:
            ray.shutdown()
    return failures


def _run_task(spec: RunSpec, path: str) -> None:
    train(spec.config, out=path, resume=True, progress=False)


def _listen(events: Any, done: dict[str, int], display: StudyProgress) -> None:
    while True:
        try:
            event = events.get(timeout=1.0)
        except queue_module.Empty:
            continue
        except (EOFError, OSError):
            # The manager serving the queue is gone (a signal to every process of the study ended it first):
            # no more progress comes, and the study's process reports how it ended.
            return
        if event is None:
            return
        name, recorded = event
        display.add(recorded - done[name])
        done[name] = recorded
