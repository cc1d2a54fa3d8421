"""The thread of a real-time run's control loop: its scheduling, its memory, and the garbage collector kept out of
its cycle, as ROS 2's real-time guidance and SenseAct keep everything else off a control loop's path.

With ``rt_priority`` the control loop's thread runs under SCHED_FIFO at that priority: when its period comes it
takes a core from any thread of normal priority, so a busy process beside it no longer delays it. That thread
alone: Linux schedules threads, and ``sched_setscheduler`` with pid 0 sets the policy of the calling thread only
(POSIX describes the call per process; Linux applies it per thread, which this module relies on and a test
checks), so ``os.sched_setscheduler`` needs no help from the engine. A new thread inherits its creator's policy,
so the loop raises its priority once the learner's thread has started: the learner, and the threads torch starts
from it, stay at normal priority and take what the loop leaves. Unless ``rt_learner_priority`` puts the learner
under SCHED_FIFO too, below the loop: the loop waits for the GIL whenever the learner holds it, and a learner of
normal priority that another process preempts keeps the GIL, and the loop waiting, until the kernel runs it
again. A real-time learner rests for a share of its time (:func:`rt_work_share` says why).

Memory is locked (``mlockall``, in the engine: Python has no call for it) where the process may lock all of it,
so that no page the loop touches is faulted in or swapped back inside a period.

Real-time priority orders the threads of the computer it runs on; it cannot give back time that the host of a virtual
machine takes from it (steal), which the guest's scheduler never sees. docs/guide/realtime.md has the measurements.

The garbage collector is the process's, not a thread's: a collection runs in whichever thread allocated last and
holds the GIL throughout, so a full one, triggered by the learner, stops the control loop too. For a real-time run
every object alive when the loop starts is frozen (never traversed again), automatic collection is off, and the
loop collects between episodes, where the plant is not running.
"""

from __future__ import annotations

import gc
import os
import resource
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ._core import lock_memory, unlock_memory

if TYPE_CHECKING:
    from .config import Config

__all__ = ["ControlThread", "Scheduling", "SchedulingError", "require_realtime_priority", "rt_work_share",
           "thread_scheduling"]

_CAP_SYS_NICE = 23
_CAP_IPC_LOCK = 14


class SchedulingError(RuntimeError):
    """Real-time scheduling was asked for and this process may not have it; the run did not start."""


@dataclass(frozen=True)
class Scheduling:
    """The scheduling a thread ran under."""

    policy: str
    """The kernel's name of its policy: ``SCHED_FIFO`` or ``SCHED_RR`` (real time), ``SCHED_OTHER`` (normal),
    ``SCHED_BATCH``, ``SCHED_IDLE``; ``unknown`` where the system does not say."""
    priority: int
    """Its static priority: 1 to 99 under a real-time policy, 0 under the others."""
    memory_locked: bool
    """Whether the process's memory was locked in RAM."""

    def columns(self) -> dict[str, float]:
        """The episode row's columns for it: ``rt_priority`` (0: not real time) and ``memory_locked`` (0 or 1)."""
        return {"rt_priority": float(self.priority), "memory_locked": float(self.memory_locked)}

    def __str__(self) -> str:
        policy = f"{self.policy} at priority {self.priority}" if self.priority else f"normal ({self.policy})"
        return f"{policy}, memory {'locked' if self.memory_locked else 'not locked'}"


def thread_scheduling(memory_locked: bool = False) -> Scheduling:
    """The calling thread's scheduling, as the kernel reports it."""
    if not hasattr(os, "sched_getscheduler"):
        return Scheduling("unknown", 0, memory_locked)
    policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    names = {getattr(os, name): name for name in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO",
                                                  "SCHED_RR") if hasattr(os, name)}
    return Scheduling(names.get(policy, "unknown"), os.sched_getparam(0).sched_priority, memory_locked)


def require_realtime_priority(priority: int) -> None:
    """SchedulingError, in one line that says what to do, unless the calling thread may run under SCHED_FIFO at
    ``priority``; tried by setting it and putting the thread's scheduling back."""
    if not (sys.platform.startswith("linux") and hasattr(os, "sched_setscheduler")):
        # Windows' thread priorities and macOS's time-constraint policy are other models, untested here: refused
        # rather than approximated.
        raise SchedulingError(f"rt_priority: real-time scheduling of the control loop's thread (SCHED_FIFO) is "
                              f"implemented on Linux only, not on {sys.platform}; run without rt_priority")
    policy, parameters = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise SchedulingError(_refusal(priority)) from None
    os.sched_setscheduler(0, policy, parameters)


def _refusal(priority: int) -> str:
    if _has_capability(_CAP_SYS_NICE):
        return (f"rt_priority {priority}: the kernel refused SCHED_FIFO although this process has CAP_SYS_NICE, "
                "so its control group has no real-time budget (cpu.rt_runtime_us): give it one, or run without "
                "rt_priority")
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return (f"rt_priority {priority}: this process may not use SCHED_FIFO (it needs CAP_SYS_NICE, or an "
            f"RLIMIT_RTPRIO of at least {priority}; it has {soft}): raise the limit with "
            f"'sudo prlimit --rtprio={priority} --pid $$' for this shell or '<user> - rtprio {priority}' in "
            f"/etc/security/limits.conf, or start the run under 'sudo chrt -f {priority}' without rt_priority "
            "(the learner then runs at that priority too)")


def rt_work_share() -> float:
    """The share of its time that a real-time thread with work always waiting (a learner) may run.

    The kernel lets real-time threads run for sched_rt_runtime_us of every sched_rt_period_us (Linux's default:
    0.95 s of every second) and then stops them all, on that processor, for the rest of the period (50 ms by
    default): a thread of ours stopped while it holds the GIL stops the control loop for as long. So such a thread
    rests for its part of every cycle and stays 0.05 below the budget; 1.0 where the kernel sets none, 0.9 where
    it cannot be read.
    """
    try:
        runtime, period = (int(Path(f"/proc/sys/kernel/sched_rt_{name}_us").read_text())
                           for name in ("runtime", "period"))
    except (OSError, ValueError):
        return 0.9
    if runtime < 0:
        return 1.0
    return max(0.1, min(1.0, runtime / period - 0.05))


def _has_capability(bit: int) -> bool:
    """Whether the process's effective capabilities hold ``bit`` (Linux; False where it cannot be read)."""
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return False
    for line in status.splitlines():
        if line.startswith("CapEff:"):
            return bool(int(line.split()[1], 16) >> bit & 1)
    return False


def _may_lock_everything() -> bool:
    # mlockall with MCL_FUTURE succeeds under a finite RLIMIT_MEMLOCK while the process is small, and then every
    # later allocation beyond the limit fails: lock only where nothing limits it.
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return soft == resource.RLIM_INFINITY or _has_capability(_CAP_IPC_LOCK)


class ControlThread:
    """The control loop's thread for a real-time run: at ``rt_priority`` under SCHED_FIFO with the memory locked
    where it may be (``rt_priority`` None: the scheduling it has), and the garbage collector outside its cycle.
    With ``realtime`` False (a run whose task waits for the agent) it changes nothing.

    Made before the run starts, so that a priority the process may not take refuses the run
    (:class:`SchedulingError`) before anything is written. :meth:`running` then holds it for the run, in the
    thread that runs the loop; :meth:`between_episodes` collects the garbage of the episode that ended.
    """

    def __init__(self, rt_priority: int | None, *, realtime: bool = True) -> None:
        if rt_priority is not None and not realtime:
            raise ValueError("rt_priority is for a real-time run's control loop")
        self.rt_priority, self.realtime = rt_priority, realtime
        if rt_priority is not None:
            require_realtime_priority(rt_priority)
        self.scheduling = thread_scheduling()
        """The calling thread's scheduling: what the loop runs under once :meth:`running` has begun."""

    @classmethod
    def for_run(cls, config: Config) -> ControlThread:
        """The control thread of a run with these settings."""
        return cls(config.rt_priority, realtime=config.realtime is not None)

    @contextmanager
    def running(self) -> Iterator[Scheduling]:
        """The calling thread at the priority, the memory locked and the collector frozen, for the block; each put
        back as it was after it. Yields the scheduling in force, as the kernel reports it."""
        if not self.realtime:
            yield self.scheduling
            return
        with _collector_between_episodes(), _memory_locked(self.rt_priority is not None) as locked:
            before = (os.sched_getscheduler(0), os.sched_getparam(0)) if self.rt_priority is not None else None
            if self.rt_priority is not None:
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
                except PermissionError:
                    raise SchedulingError(_refusal(self.rt_priority)) from None
            try:
                self.scheduling = thread_scheduling(locked)
                yield self.scheduling
            finally:
                if before is not None:
                    os.sched_setscheduler(0, *before)

    def between_episodes(self) -> None:
        """Collect what the episode left (automatic collection is off while :meth:`running`)."""
        if self.realtime:
            gc.collect()


@contextmanager
def _collector_between_episodes() -> Iterator[None]:
    gc.collect()
    # What the run has made so far (torch's modules, the networks, the replay) is never traversed again, so the
    # collections between episodes cost what an episode allocated, not what the process holds.
    froze = gc.get_freeze_count() == 0
    gc.freeze()
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
        if froze:
            gc.unfreeze()


@contextmanager
def _memory_locked(wanted: bool) -> Iterator[bool]:
    """Yields whether the memory is locked for the block."""
    if not (wanted and _may_lock_everything()) or lock_memory() != 0:
        yield False
        return
    try:
        yield True
    finally:
        failed = unlock_memory()
        if failed:
            raise OSError(failed, f"cannot unlock the process's memory: {os.strerror(failed)}")

