"""A run's life, the same in every mode: how it starts or resumes, its folder, the record of each episode and the
``on_episode`` stop, the evaluation and checkpoint cadence, what an interrupt writes, and the result.

The modes differ only in how they collect experience and learn: the single-process loop (:mod:`pe_ddpg.loop`,
Algorithm 1, and its real-time variant) and the distributed driver (:mod:`pe_ddpg.distributed.run`) each make
their agent and replay, restore them from :attr:`RunLifecycle.checkpoint`, and hand every finished episode to
:meth:`RunLifecycle.episode_ended`, which does what is due after it. A mode tells the lifecycle how to act for an
evaluation, how to hold its learner still, and what its state is (:class:`Snapshot`); the lifecycle writes every
checkpoint.

Interrupts. While a run collects, the first SIGINT or SIGTERM does not stop it where it is. The episode in progress
is finished if that takes at most ``interrupt_grace`` seconds from the signal, and the run then writes a checkpoint
holding every finished episode and everything learned; an episode that would take longer is cut short, and the
checkpoint holds the episodes before it and what was learned during it (a warning names the episode, which a
resumed run plays again). A distributed run's actors are always in the middle of episodes: its driver stops at the
next moment its books agree, with the episodes that came in. Only then does the signal act as it would have: the
command line exits with 128 + its number (130, 143), a caller's handler runs, or the process ends by the signal's
default action. A second signal acts at once, leaving the newest checkpoint written before it. So an interrupted
run ends within ``interrupt_grace`` plus one checkpoint's writing (docs/results/interrupts.md has the times), and a
single-process run resumed from there computes the episodes an unbroken one would have.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np

from .buffers import AnyBuffer
from .checkpoint import Checkpoint, read_checkpoint, read_newest_intact, write_checkpoint
from .config import Config
from .envs import task_sizes
from .evaluation import PeriodicEvaluation
from .progress import RunProgress, progress_style
from .run_folder import EpisodeCallback, RunFolder, TrainResult, default_run_path, require_resumable

if TYPE_CHECKING:
    from .agent import Agent

__all__ = ["RunLifecycle", "Snapshot"]

_log = logging.getLogger("pe_ddpg")
_INTERRUPTS = (signal.SIGINT, signal.SIGTERM)


@dataclass
class Snapshot:
    """A mode's state at a moment it is consistent: what a checkpoint holds besides the finished episodes' count."""

    total_steps: int
    agent_state: dict[str, Any]
    buffers: AnyBuffer | Sequence[AnyBuffer]
    """The replay buffer, or a distributed run's shards in order."""
    rng_states: dict[str, Any]
    counters: dict[str, int] | None = None
    """A distributed run's learner and ledger counters."""


class _StoppedError(Exception):
    """The run stopped on an interrupt whose handler did not raise: the mode returns its result as after a stop."""


class RunLifecycle:
    """One run, from its folder to its result; see the module docstring.

    Made with the run's arguments (those of :func:`pe_ddpg.train`), it finds the checkpoint to resume from and
    checks that the run may continue from it, writing nothing. A mode then makes what it needs, restores it from
    :attr:`checkpoint`, and runs inside :meth:`open` (the run folder) and :meth:`collecting` (the interrupts),
    calling :meth:`going` before each episode (a distributed driver: before each round of its loop),
    :meth:`check_interrupt` before each step of an episode, and :meth:`episode_ended` after it.
    """

    def __init__(self, config: Config, *, out: str | Path | None, resume: bool, progress: bool | None,
                 stop_after: int | None, on_episode: EpisodeCallback | None) -> None:
        self.config = config
        self.path = Path(out) if out is not None else default_run_path(config)
        self.resume = resume
        self.checkpoint: Checkpoint | None = (
            read_newest_intact(self.path / "checkpoints", partial(read_checkpoint, sizes=task_sizes))
            if resume else None)
        """The newest intact checkpoint of the run being resumed (None: the run starts from nothing)."""
        if resume:
            require_resumable(self.path, config, self.checkpoint)
        self.episodes_done = self.checkpoint.episodes_done if self.checkpoint is not None else 0
        self.total_steps = self.checkpoint.total_steps if self.checkpoint is not None else 0
        """Environment steps up to the end of the last finished episode."""
        self.last_checkpoint = self.checkpoint.path if self.checkpoint is not None else None
        self.last_counters = dict(self.checkpoint.counters) if self.checkpoint is not None else {}
        """The counters (:attr:`Snapshot.counters`) of :attr:`last_checkpoint`."""
        self._first_episode = self.episodes_done
        self._budget = config.episodes if config.steps is None else sys.maxsize
        self.stop_at = self._budget if stop_after is None else min(self._budget, self.episodes_done + stop_after)
        self._progress, self._on_episode = progress, on_episode
        self._folder: RunFolder | None = None
        self._evaluation: PeriodicEvaluation | None = None
        self._display: RunProgress | None = None
        self._act: Callable[[np.ndarray], np.ndarray] | None = None
        self._paused: Callable[[], AbstractContextManager[object]] | None = None
        self._snapshot: Callable[[bool], Snapshot] | None = None
        self._written: tuple[int, int] | None = None  # (episodes, steps) of the checkpoint written last
        self._last_written_at = time.monotonic()
        self._interrupt: tuple[int, float] | None = None  # the first signal's number and time
        self._previous: dict[int, Any] = {}

    # ---------------------------------------------------------------- the run folder

    @property
    def folder(self) -> RunFolder:
        if self._folder is None:
            raise RuntimeError("the run folder is made by RunLifecycle.open")
        return self._folder

    @contextmanager
    def open(self) -> Iterator[RunFolder]:
        """The run folder for the block: made, or on resume reopened with the episodes after the checkpoint (all,
        without one) to be done again; a run that fails before its first episode leaves no folder behind."""
        folder = RunFolder.create(self.path, self.config, resume=self.resume, episodes_done=self.episodes_done)
        self._folder = folder
        try:
            if self.config.eval_every is not None:
                self._evaluation = PeriodicEvaluation(self.config, folder)
            self._display = RunProgress(self.config.episodes if self.config.steps is None else None,
                                        self.config.steps, progress_style(self._progress))
            yield folder
        except BaseException:
            if self.episodes_done == self._first_episode:
                folder.discard()
            raise
        finally:
            if self._display is not None:
                self._display.close()
            if self._evaluation is not None:
                self._evaluation.close()
            folder.close()

    # ---------------------------------------------------------------- collecting

    @contextmanager
    def collecting(self, *, act: Callable[[np.ndarray], np.ndarray],
                   paused: Callable[[], AbstractContextManager[object]],
                   snapshot: Callable[[bool], Snapshot]) -> Iterator[None]:
        """The span in which the mode collects and learns, inside :meth:`open`.

        act: the policy an evaluation plays. paused: a block in which the learner is still (one policy for a
        whole evaluation; a consistent checkpoint). snapshot: the mode's state for a checkpoint, called in that
        block; its argument is True for the run's last checkpoint.

        Interrupts are held to the episode's end as the module docstring says (in the main thread, and a signal
        that is ignored stays ignored); a stop on an interrupt whose own handler does not raise ends the block
        quietly, and the mode returns its result.
        """
        self._act, self._paused, self._snapshot = act, paused, snapshot
        self._last_written_at = time.monotonic()
        self._hold_interrupts()
        try:
            yield
        except _StoppedError:
            pass
        finally:
            self._restore_handlers()

    def budget_spent(self, total_steps: int) -> bool:
        """Whether ``total_steps`` reach a budget of steps (``steps``): the episode in progress ends there."""
        return self.config.steps is not None and total_steps >= self.config.steps

    def going(self) -> bool:
        """Whether the run goes on; an interrupt that came since the last episode ends it here, with a checkpoint."""
        if self._interrupt is not None:
            self._end_interrupted(cut=None)
        return self.episodes_done < self.stop_at and not self.budget_spent(self.total_steps)

    def check_interrupt(self, episode_steps: int) -> None:
        """Before each step of an episode, ``episode_steps`` taken: once an interrupt's grace has run out, the
        episode is cut short and the run ends with a checkpoint of the finished episodes."""
        if self._interrupt is not None and time.monotonic() - self._interrupt[1] > self.config.interrupt_grace:
            self._end_interrupted(cut=episode_steps)

    def episode_ended(self, record: dict[str, float]) -> None:
        """Record a finished episode (its row of episodes.csv) and do what is due after it: the ``on_episode``
        call, an evaluation, a checkpoint, the end of an interrupted run."""
        folder = self.folder
        folder.append_episode(record)
        self.episodes_done += 1
        self.total_steps = int(record["total_steps"])
        if self._display is not None:
            self._display.show(record, folder.returns)
        try:
            if self._on_episode is not None and self._on_episode(record) is False:
                self.stop_at = self.episodes_done
        except KeyboardInterrupt:  # a callback's interrupt comes here, where a checkpoint is consistent
            self._checkpoint(final=False)
            raise
        if self._interrupt is not None:
            self._end_interrupted(cut=None)
        ending = self.episodes_done == self._budget or self.budget_spent(self.total_steps)
        final = ending or self.episodes_done >= self.stop_at
        evaluating = self._evaluation is not None and self._evaluation.due(self.total_steps, ending=ending)
        every = self.config.checkpoint_seconds
        checkpointing = (final or self.episodes_done % self.config.checkpoint_every == 0
                         or (every is not None and time.monotonic() - self._last_written_at >= every))
        if evaluating and self._evaluation is not None and self._act is not None and self._paused is not None:
            with self._paused():
                self._evaluation.run(self._act, self.episodes_done, self.total_steps)
        if checkpointing:
            self._checkpoint(final=final)

    def result(self, agent: Agent, metrics: dict[str, float] | None = None) -> TrainResult:
        """The run's result, from its folder's records."""
        return TrainResult(run_dir=self.path, config=self.config, agent=agent, episodes=self.folder.read_episodes(),
                           metrics=metrics or {})

    # ---------------------------------------------------------------- checkpoints

    def _checkpoint(self, *, final: bool) -> None:
        """Write a checkpoint of the finished episodes and the mode's state, unless this call has finished none
        (the last one holds everything then) or it is written already."""
        if self.episodes_done == self._first_episode or self._snapshot is None or self._paused is None:
            return
        with self._paused():
            state = self._snapshot(final)
            if self._written == (self.episodes_done, state.total_steps):
                return
            self.last_checkpoint = write_checkpoint(
                self.folder.checkpoints, config=self.config, episodes_done=self.episodes_done,
                total_steps=state.total_steps, agent_state=state.agent_state, buffer=state.buffers,
                rng_states=state.rng_states, keep=self.config.keep_checkpoints, counters=state.counters)
        self.last_counters = dict(state.counters or {})
        self._written = (self.episodes_done, state.total_steps)
        self._last_written_at = time.monotonic()

    # ---------------------------------------------------------------- interrupts

    def _hold_interrupts(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # only the main thread receives signals, and only it can set their handlers
        for number in _INTERRUPTS:
            handler = signal.getsignal(number)
            if handler is not signal.SIG_IGN and handler is not None:
                self._previous[number] = handler
                signal.signal(number, self._received)

    def _restore_handlers(self) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}

    def _received(self, number: int, frame: FrameType | None) -> None:
        if self._interrupt is None:
            self._interrupt = (number, time.monotonic())
            return
        previous = self._previous.get(number, signal.SIG_DFL)
        self._restore_handlers()
        _deliver(number, previous, frame)

    def _end_interrupted(self, *, cut: int | None) -> None:
        """Write the interrupt's checkpoint, then let the signal act as it would have; raises."""
        assert self._interrupt is not None
        number = self._interrupt[0]
        if cut is not None:
            _log.warning("%s came during episode %d and it was not over %g s later (interrupt_grace): it is not "
                         "recorded, and a resumed run plays it again (%d of its steps are in the replay)",
                         signal.Signals(number).name, self.episodes_done + 1, self.config.interrupt_grace, cut)
        self._checkpoint(final=False)
        previous = self._previous.get(number, signal.SIG_DFL)
        self._restore_handlers()
        _deliver(number, previous, None)
        raise _StoppedError


def _deliver(number: int, handler: Any, frame: FrameType | None) -> None:
    """Signal ``number``, to the handler that was set before the run's (the process's default action for SIG_DFL)."""
    if callable(handler):
        handler(number, frame)
    elif handler == signal.SIG_DFL:
        signal.signal(number, signal.SIG_DFL)
        signal.raise_signal(number)
