"""Who makes the updates of the single-process loop: the loop itself between steps, or a thread beside it.

Algorithm 1 updates inside the control loop: one minibatch every ``replay_period`` steps, so every such step
waits for a gradient step. :class:`InlineLearner` is that, line for line, and what every run uses unless it is
asked to run a real-time plant asynchronously. :class:`BackgroundLearner` is the asynchronous learner of Yuan &
Mahmood (2022) for one plant: a thread that samples, updates and reprioritizes as fast as it can from the same
replay while the control loop observes, acts, steps and stores at its period, never waiting for it.

Why a thread, not a second process: the engine's calls and torch's kernels release the GIL, so the learner's
arithmetic runs on the other core while the control loop runs; what still takes the GIL (the Python between
kernels) is short, and :func:`short_switch_interval` makes the interpreter hand it over within 0.2 ms rather than
5 ms. A thread shares the replay and the agent without copies, and a checkpoint is the one every run writes.
docs/guide/realtime.md has the measurements behind the choice.

The control loop acts with a copy of the actor, never with the networks being trained (a forward pass during
Adam's in-place step would read half-updated weights): after each update the learner copies the actor's weights
into a staging copy under a lock, and the control loop, before it acts, takes the fresh weights only if it gets
the lock at once. If the learner holds it, the loop acts with the previous weights: it never waits.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

from .agent import Agent
from .buffers import AnyBuffer as Buffer
from .config import Config
from .networks import Actor
from .scheduling import rt_work_share
from .stats import BetaSchedule, UpdateStats

__all__ = ["BackgroundLearner", "InlineLearner", "LearnerError", "LoopLearner", "make_learner",
           "short_switch_interval"]

SWITCH_INTERVAL = 2e-4
"""Seconds a thread may hold the GIL while another waits for it, during an asynchronous run (Python's default is
5e-3: the control loop could wait that long for the learner's Python between two kernels)."""

RT_CYCLE = 0.05
"""Seconds of a real-time learner's cycle of work and rest (pe_ddpg.scheduling.rt_work_share gives the share that
works): short beside the kernel's budget period, long beside an update."""

PAUSE_TIMEOUT = 600.0
"""Seconds the control loop waits for the learner to finish its update before a checkpoint: far above an update's
time, it only turns a learner that hangs into an error instead of a run that never ends."""


class LearnerError(RuntimeError):
    """The background learner failed or stopped answering; the run ends with this, its cause chained."""


class InlineLearner:
    """Algorithm 1's updates, in the control loop: one minibatch update every ``replay_period`` steps."""

    def __init__(self, agent: Agent, buffer: Buffer, beta_at: BetaSchedule, *, batch_size: int,
                 learning_starts: int, replay_period: int) -> None:
        self.agent, self.buffer, self.beta_at = agent, buffer, beta_at
        self.batch_size, self.learning_starts, self.replay_period = batch_size, learning_starts, replay_period
        self.updates = 0
        self.first_update_at: float | None = None
        """time.perf_counter() at the first update of this run (None before it)."""
        self._stats = UpdateStats()

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.act(obs)

    def step_taken(self, total_steps: int) -> None:
        """After environment step number ``total_steps`` has been stored."""
        if total_steps >= self.learning_starts and total_steps % self.replay_period == 0:
            beta = self.beta_at(total_steps)
            batch = self.buffer.sample(self.batch_size, beta=beta)
            update = self.agent.update(batch)
            self.buffer.update_priorities(batch.indices, update.td_errors, generations=batch.generations)
            self._stats.record(update, beta)
            self.updates += 1
            if self.first_update_at is None:
                self.first_update_at = time.perf_counter()

    def take_stats(self) -> UpdateStats:
        """The updates since the previous call."""
        stats, self._stats = self._stats, UpdateStats()
        return stats

    @contextmanager
    def running(self) -> Iterator[None]:
        """The span of the run (nothing to start or stop here)."""
        yield

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Nothing runs between steps here: the agent and the buffer are still while the loop is."""
        yield


class BackgroundLearner:
    """Updates from a thread, as fast as it can, from the step at which learning starts.

    The thread runs while :meth:`running`'s block does, and is stopped and joined when it ends, whatever ends
    it. Inside, the control loop calls :meth:`act` and :meth:`step_taken` (which never wait) at every step, and
    :meth:`paused` around a checkpoint or an evaluation; the learner's failure comes back from the next
    :meth:`step_taken` as :class:`LearnerError`.

    ``rt_priority``: the thread runs under SCHED_FIFO at that priority (None: the scheduling of the thread that
    starts it). pe_ddpg.scheduling says why a real-time control loop may want its learner there too.
    """

    def __init__(self, agent: Agent, buffer: Buffer, beta_at: BetaSchedule, *, batch_size: int,
                 learning_starts: int, rt_priority: int | None = None) -> None:
        self.agent, self.buffer, self.beta_at = agent, buffer, beta_at
        self.batch_size, self.learning_starts, self.rt_priority = batch_size, learning_starts, rt_priority
        self.updates = 0
        self.first_update_at: float | None = None
        """time.perf_counter() at the first update of this run (None before it)."""
        self._stats = UpdateStats()
        self._stats_lock = threading.Lock()
        # The acting copy, in numpy on the CPU (acting always runs there; Actor.numpy_forward says why numpy), and
        # the staging copy the learner writes.
        self._acting = agent.actor.numpy_weights()
        self._staging = agent.actor.numpy_weights()
        self._staging_lock = threading.Lock()
        self._fresh = False
        self._steps = 0
        self._state = threading.Condition()  # guards the three requests below and wakes the thread for each
        self._stop = self._pause = self._is_paused = False
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="pe_ddpg-learner", daemon=True)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """mu(obs) with the newest weights the learner has published, float32 in [-1, 1]."""
        if self._fresh and self._staging_lock.acquire(blocking=False):
            try:
                for acting, staged in zip(self._acting, self._staging, strict=True):
                    np.copyto(acting, staged)
                self._fresh = False
            finally:
                self._staging_lock.release()
        return Actor.numpy_forward(self._acting, obs)

    def step_taken(self, total_steps: int) -> None:
        """Environment step number ``total_steps`` is stored: the learner may sample it, and starts once
        learning_starts steps are in."""
        if self._error is not None:
            raise LearnerError(f"the background learner failed: {self._error!r}") from self._error
        starts = self._steps < self.learning_starts <= total_steps
        self._steps = total_steps
        if starts:
            with self._state:
                self._state.notify_all()

    def take_stats(self) -> UpdateStats:
        """The updates since the previous call."""
        with self._stats_lock:
            stats, self._stats = self._stats, UpdateStats()
        return stats

    @contextmanager
    def paused(self) -> Iterator[None]:
        """The learner between two updates, for as long as the block runs (a checkpoint's consistent state)."""
        with self._state:
            self._pause = True
            self._state.notify_all()
            if not self._state.wait_for(lambda: self._is_paused or not self._thread.is_alive(), PAUSE_TIMEOUT):
                self._pause = False
                raise LearnerError(f"the background learner did not pause within {PAUSE_TIMEOUT:g} s")
        try:
            yield
        finally:
            with self._state:
                self._pause = False
                self._state.notify_all()

    @contextmanager
    def running(self) -> Iterator[None]:
        """The thread, for the block, with the interpreter's switch interval short (:data:`SWITCH_INTERVAL`)."""
        with short_switch_interval():
            self._thread.start()
            try:
                yield
            finally:
                with self._state:
                    self._stop = True  # after the current update
                    self._state.notify_all()
                self._thread.join(PAUSE_TIMEOUT)

    def _run(self) -> None:
        try:
            work_share = None
            if self.rt_priority is not None:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
                work_share = rt_work_share()
            worked = 0.0  # seconds of updates since the last rest
            while self._ready_to_update():
                begun = time.perf_counter()
                beta = self.beta_at(self._steps)
                batch = self.buffer.sample(self.batch_size, beta=beta)
                update = self.agent.update(batch)
                self.buffer.update_priorities(batch.indices, update.td_errors, generations=batch.generations)
                with self._stats_lock:
                    self._stats.record(update, beta)
                    self.updates += 1
                if self.first_update_at is None:
                    self.first_update_at = time.perf_counter()
                with self._staging_lock, torch.no_grad():
                    for staged, parameter in zip(self._staging, self.agent.actor.parameters(), strict=True):
                        np.copyto(staged, parameter.cpu().numpy())
                    self._fresh = True
                worked += time.perf_counter() - begun
                if work_share is not None and work_share < 1.0 and worked >= work_share * RT_CYCLE:
                    time.sleep(worked * (1.0 - work_share) / work_share)
                    worked = 0.0
        except BaseException as error:  # the control loop ends the run with it
            self._error = error
        finally:
            with self._state:
                self._state.notify_all()  # a pause waiting for this thread sees it gone

    def _ready_to_update(self) -> bool:
        """Wait while learning has not started or a pause is asked for; False once asked to stop."""
        if not (self._pause or self._steps < self.learning_starts) and not self._stop:
            return True  # the common case, without taking the lock
        with self._state:
            while not self._stop and (self._pause or self._steps < self.learning_starts):
                self._is_paused = self._pause
                self._state.notify_all()
                self._state.wait()
            self._is_paused = False
            return not self._stop


@contextmanager
def short_switch_interval(seconds: float = SWITCH_INTERVAL) -> Iterator[None]:
    """The interpreter's switch interval at ``seconds`` for the block, put back as it was after it."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


LoopLearner = InlineLearner | BackgroundLearner
"""The learner of the single-process loop (pe_ddpg.distributed.learner.Learner is the distributed run's)."""


def make_learner(config: Config, agent: Agent, buffer: Buffer, beta_at: BetaSchedule) -> LoopLearner:
    """The background learner for an asynchronous real-time run, Algorithm 1's inline one for every other."""
    if config.realtime is not None and config.realtime_learner == "async":
        return BackgroundLearner(agent, buffer, beta_at, batch_size=config.batch_size,
                                 learning_starts=config.learning_starts, rt_priority=config.rt_learner_priority)
    return InlineLearner(agent, buffer, beta_at, batch_size=config.batch_size,
                         learning_starts=config.learning_starts, replay_period=config.replay_period)
