"""A plant that does not wait: any gymnasium task advancing with wall time at a fixed period.

On hardware the world moves on while the agent computes. :class:`RealTime`
models that on a simulated task, as the real-time MDP of Ramstedt & Pal (2019)
and the fixed action cycle of SenseAct (Mahmood et al., 2018) describe it:

- the plant steps at every period boundary; the action in force is held from
  one boundary to the next;
- an agent that calls ``step`` within the period has its action applied at the
  next boundary (the wrapper sleeps until then) and sees the task unchanged;
- an agent that calls late has missed boundaries: at each the plant stepped with
  the held action, and those rewards are part of what ``step`` returns, so the
  episode return is what the plant collected.

Time comes from a :class:`Clock`: :class:`WallClock` for a real run,
:class:`ManualClock` for tests, where compute time is simulated by advancing it.
:func:`task_at_rate` runs a task that integrates with a ``dt`` (Pendulum-v1) at
another rate; :func:`realtime_task` does that and wraps it. docs/guide/realtime.md
has the model and its reasons.
"""

from __future__ import annotations

import copy
import math
import statistics
import time
from array import array
from dataclasses import dataclass
from typing import Any, Protocol, SupportsFloat, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TransformReward

from ._core import precise_wait
from .config import ConfigError, positive_finite
from .errors import RunError
from .scheduling import Scheduling

__all__ = ["PROBE_STEPS", "Clock", "ManualClock", "RealTime", "Timing", "TimingSummary", "UpdateCount", "WallClock",
           "realtime_metrics", "realtime_record", "realtime_task", "task_at_rate", "task_with_period"]

ObsType = TypeVar("ObsType")
ActType = TypeVar("ActType")

PROBE_STEPS = 10
"""The task's own step time is the median of its first this many steps: enough that one slow first call (a cache
warming up) does not decide, few enough that a task too slow for its period is refused in its first episode."""

# An agent calling exactly at a boundary is on time; this many periods of slack keeps a rounding error in
# ``origin + k * period`` (about 1e-16 relative) from turning that call into a missed period.
_BOUNDARY_SLACK = 1e-9


class Clock(Protocol):
    """Where the plant's time comes from: seconds on a monotonic scale, and a way to wait for a moment on it."""

    def now(self) -> float:
        """The current time in seconds."""
        ...

    def sleep_until(self, deadline: float) -> None:
        """Return at ``deadline`` or just after it, never before; at once if it has passed."""
        ...


class WallClock:
    """``time.perf_counter`` and a wait precise to microseconds, which leaves the GIL to other threads.

    ``time.sleep`` alone wakes late: Linux adds its timer slack (50 us for a normal thread) and the scheduler's
    wake-up latency, which on a busy machine reaches milliseconds (docs/guide/realtime.md gives its quantiles). So the
    clock sleeps until ``spin`` seconds before the deadline (1 ms by default, above the usual p99 of that
    latency) and busy-waits the rest, in the engine (``pe_ddpg._core.precise_wait``) with the GIL released: a
    learner thread beside the control loop keeps running through the wait. A busy-wait in Python would hold the
    GIL for up to ``spin`` every period, taking that time from the learner's updates. The cost is up to ``spin``
    of one core per period.
    """

    def __init__(self, spin: float = 0.001) -> None:
        self.spin = positive_finite(spin, "spin")

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline: float) -> None:
        # A duration, not the moment: the engine's steady clock need not share perf_counter's origin.
        precise_wait(deadline - time.perf_counter(), self.spin)


class ManualClock:
    """A clock that moves only when told: deterministic tests, with an agent's compute time as ``advance``.

    ``sleep_until`` jumps to the deadline, as a perfect sleep would.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = start

    def now(self) -> float:
        return self._now

    def sleep_until(self, deadline: float) -> None:
        self._now = max(self._now, deadline)

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` pass (an agent computing, or a task's own step taking time)."""
        if not seconds >= 0:
            raise ValueError(f"a clock cannot go back: advance by {seconds!r} seconds")
        self._now += seconds


@dataclass(frozen=True)
class TimingSummary:
    """The action cycle over a span of steps, as SenseAct reports it beside the returns.

    The achieved periods and their errors |achieved period - period| are in seconds, over the steps that had a
    previous action in their episode (NaN when none did); a late step's achieved period includes the periods it
    missed.
    """

    period: float
    steps: int
    median_error: float
    p99_error: float
    max_error: float
    late_steps: int
    late_periods: int
    median_period: float
    p99_period: float
    max_period: float

    @property
    def late_per_1000(self) -> float:
        """Late steps per 1,000 steps (NaN over no steps)."""
        return 1000.0 * self.late_steps / self.steps if self.steps else math.nan


class Timing:
    """Per step, the achieved action cycle and the periods missed; totals for the whole life of the wrapper.

    A training loop reads :meth:`summary` per episode (``since`` the step count at its start) and for the run.
    Another thread may call it while the control loop steps: it works on copies of the two arrays, cut to the
    same steps, each taken in one operation under the GIL.
    """

    def __init__(self, period: float) -> None:
        self.period = period
        # arrays, not lists: 16 bytes a step, so a run of millions of steps keeps every one.
        self._achieved = array("d")
        self._late = array("q")
        self.late_steps = 0
        self.late_periods = 0

    @property
    def steps(self) -> int:
        """Steps recorded: every call of ``step``."""
        return len(self._late)

    @property
    def achieved_periods(self) -> np.ndarray:
        """Seconds from the previous step's action to each step's; NaN for an episode's first step and for a step
        whose episode ended in its missed periods (its action was never applied)."""
        return np.frombuffer(self._achieved[:], dtype=np.float64)

    @property
    def late_periods_per_step(self) -> np.ndarray:
        """How many periods the plant ran on the held action before each step."""
        return np.frombuffer(self._late[:], dtype=np.int64)

    def record(self, achieved_period: float, late_periods: int) -> None:
        """One step: its achieved period (NaN where it has none) and the periods it missed."""
        self._achieved.append(achieved_period)
        self._late.append(late_periods)
        if late_periods:
            self.late_steps += 1
            self.late_periods += late_periods

    def summary(self, since: int = 0) -> TimingSummary:
        """The steps from step number ``since`` on (0: all of them)."""
        late = np.frombuffer(self._late[since:], dtype=np.int64)
        achieved = np.frombuffer(self._achieved[since:since + len(late)], dtype=np.float64)
        periods = achieved[~np.isnan(achieved)]
        errors = np.abs(periods - self.period)
        if errors.size:
            median, p99, worst = (float(value) for value in np.percentile(errors, [50, 99, 100]))
            period_quantiles = [float(value) for value in np.percentile(periods, [50, 99, 100])]
        else:
            median = p99 = worst = math.nan
            period_quantiles = [math.nan] * 3
        return TimingSummary(self.period, int(late.size), median, p99, worst,
                             int(np.count_nonzero(late)), int(late.sum()), *period_quantiles)


class UpdateCount(Protocol):
    """What the run's summary reads of a learner: its updates, and when the first was made."""

    @property
    def updates(self) -> int:
        """Updates made in this run."""
        ...

    @property
    def first_update_at(self) -> float | None:
        """time.perf_counter() at the first update of this run (None before it)."""
        ...


def realtime_record(timing: TimingSummary, updates_per_second: float,
                    scheduling: Scheduling) -> dict[str, float]:
    """The real-time columns of an episode's row (pe_ddpg.run_folder.REALTIME_COLUMNS): its steps' timing, the
    learner's rate, and the scheduling the control loop ran the episode under."""
    return {"period_median_ms": 1e3 * timing.median_period, "period_p99_ms": 1e3 * timing.p99_period,
            "period_max_ms": 1e3 * timing.max_period, "period_error_p99_ms": 1e3 * timing.p99_error,
            "late_per_1000": timing.late_per_1000, "updates_per_second": updates_per_second,
            **scheduling.columns()}


def realtime_metrics(timing: TimingSummary, learner: UpdateCount, scheduling: Scheduling) -> dict[str, float]:
    """The whole run's timing, for its end summary (TrainResult.metrics); the learner's updates per second from its
    first update on (NaN without one)."""
    learning = None if learner.first_update_at is None else time.perf_counter() - learner.first_update_at
    rate = learner.updates / learning if learning else math.nan
    return {**realtime_record(timing, rate, scheduling), "period_ms": 1e3 * timing.period,
            "period_error_max_ms": 1e3 * timing.max_error, "updates": learner.updates,
            "late_steps": timing.late_steps}


class RealTime(gym.Wrapper[ObsType, ActType, ObsType, ActType]):
    """The task ``env`` as a plant stepping every ``period`` seconds of ``clock`` time.

    ``period`` defaults to the task's own ``env.unwrapped.dt`` (0.05 s for Pendulum-v1). An episode's first action
    is applied at once: a reset leaves the plant at rest in its initial state with no action in force, so there is
    nothing to hold and the episode's grid of boundaries starts there. Each later action is applied at the next
    boundary of that grid. An agent late by more than a period has the plant step with the held action at each
    boundary it missed; ``step`` then returns the newest state, the sum of every reward since the previous call,
    and ``info["late_periods"]`` (0 when on time). If the task ends during the missed periods, ``step`` returns
    that ending at once and the new action is never applied.

    The sum, rather than the new action's reward alone with the rest aside, is what the agent experienced between
    two of its decisions, and it keeps the episode return honest by default: with costs as rewards (Pendulum) a
    loop that dropped the missed periods' rewards would score a slow agent better than a fast one.

    The task's own step is timed over its first :data:`PROBE_STEPS` steps; if its median is not below the period,
    ``step`` raises ConfigError: such a plant cannot keep its rate, every cycle would be late by construction, and a
    run on it would measure the simulator rather than the agent. ``task_step_time`` keeps the measurement.
    """

    def __init__(self, env: gym.Env[ObsType, ActType], period: float | None = None, *,
                 clock: Clock | None = None) -> None:
        super().__init__(env)
        self.period = positive_finite(_own_dt(env, "give the real-time period") if period is None else period,
                                        "period")
        self.clock: Clock = WallClock() if clock is None else clock
        self.timing = Timing(self.period)
        self.task_step_time: float | None = None
        """The median of the task's first PROBE_STEPS step times in seconds; None until that many have run."""
        self._probe: list[float] = []
        self._held: ActType | None = None  # the action in force; None from a reset to the episode's first step
        self._origin = 0.0  # when the episode's first action was applied
        self._cycle = 0  # the boundary of the action in force, counted from the origin
        self._applied_at = 0.0

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
        self._held = None
        return self.env.reset(seed=seed, options=options)

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        late_periods = 0
        late_reward = 0.0
        if self._held is None:
            applied_at = self.clock.now()
            self._origin, self._cycle, achieved_period = applied_at, 0, math.nan
        else:
            elapsed = self.clock.now() - self._boundary(self._cycle)
            late_periods = max(0, math.ceil(elapsed / self.period - _BOUNDARY_SLACK) - 1)
            # The missed steps are computed now but happened at their boundaries: the time the simulation takes to
            # catch up is not the agent's, so it does not add missed periods (and the catch-up always ends).
            for missed in range(1, late_periods + 1):
                self._cycle += 1
                observation, reward, terminated, truncated, info = self._task_step(self._held)
                late_reward += float(reward)
                if terminated or truncated:
                    self.timing.record(math.nan, missed)
                    return observation, late_reward, terminated, truncated, {**info, "late_periods": missed}
            self._cycle += 1
            self.clock.sleep_until(self._boundary(self._cycle))
            applied_at = self.clock.now()
            achieved_period = applied_at - self._applied_at
        self.timing.record(achieved_period, late_periods)
        self._applied_at = applied_at
        self._held = copy.deepcopy(action)  # the agent may reuse its action's array while this one is in force
        observation, reward, terminated, truncated, info = self._task_step(action)
        if late_periods:
            reward = late_reward + float(reward)
        return observation, reward, terminated, truncated, {**info, "late_periods": late_periods}

    def _boundary(self, cycle: int) -> float:
        # From the origin each time, not by adding periods up: the grid does not drift over a long episode.
        return self._origin + cycle * self.period

    def _task_step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.task_step_time is not None:
            return self.env.step(action)
        started = self.clock.now()
        result = self.env.step(action)
        self._probe.append(self.clock.now() - started)
        if len(self._probe) == PROBE_STEPS:
            # statistics, not numpy: np.median's first call imports numpy's lazily loaded modules, which can take
            # longer than a period (bench/results/realtime.md), inside the plant's 11th one.
            self.task_step_time = float(statistics.median(self._probe))
            if self.task_step_time >= self.period:
                raise RunError(
                    f"{_task_name(self.env)} takes {self.task_step_time * 1e3:.3g} ms per step (median of its first "
                    f"{PROBE_STEPS}), not less than the real-time period of {self.period * 1e3:.3g} ms: "
                    "the plant cannot keep its rate")
        return result


def task_at_rate(env_id: str, hz: float, *, scale_reward: bool = True, **make_kwargs: Any) -> gym.Env[Any, Any]:
    """The task ``env_id`` integrating with dt = 1/hz, its episodes lasting the same plant time.

    For a task whose unwrapped env steps its dynamics by a plain ``dt`` attribute (Pendulum-v1, Acrobot-v1): dt is
    set on it and the time limit scaled by the rates (Pendulum: 200 steps at 20 Hz, 1000 at 100 Hz, 10 s each),
    rounded to whole steps. With ``scale_reward`` each reward is multiplied by dt / (the task's own dt): Pendulum's
    reward is a cost per step, not per second, so at 100 Hz an unscaled return would be five times larger for the
    same behaviour; scaled, a return is the same integral of cost over plant time at any rate and compares with the
    task's published returns. At the task's own rate it is the task unchanged. ``make_kwargs`` go to gym.make.
    """
    return task_with_period(env_id, 1.0 / positive_finite(hz, "hz"), scale_reward=scale_reward,
                            **make_kwargs)


def task_with_period(env_id: str, period: float, *, scale_reward: bool = True, max_episode_steps: int | None = None,
                     without_dt: bool = False, **make_kwargs: Any) -> gym.Env[Any, Any]:
    """:func:`task_at_rate` by the period (dt = ``period`` seconds, exactly as given), for a training run.

    max_episode_steps: the time limit in steps at this period (None: the task's own, scaled to the same plant
    time). without_dt: a task with no dt at all (a plant of one's own, stepping as the world does) is made as it is,
    rather than refused.
    """
    dt = positive_finite(period, "period")
    try:
        native = gym.make(env_id, max_episode_steps=max_episode_steps, **make_kwargs)
    except gym.error.DependencyNotInstalled:
        raise  # the caller knows which extra it needs
    except gym.error.Error as error:
        raise ConfigError(f"cannot make environment {env_id!r}: {error}") from None
    if without_dt and getattr(native.unwrapped, "dt", None) is None:
        return native
    try:
        own_dt = _own_dt(native, "only the rate of a task that integrates with one can be changed")
    except ConfigError:
        native.close()
        raise
    if dt == own_dt:
        return native
    limit = native.spec.max_episode_steps if native.spec else None
    native.close()
    steps = max_episode_steps
    if steps is None and limit is not None:
        steps = max(1, round(limit * own_dt / dt))
    env = gym.make(env_id, max_episode_steps=steps, **make_kwargs)
    try:
        env.unwrapped.dt = dt  # type: ignore[attr-defined]
    except AttributeError:
        env.close()
        raise ConfigError(f"{env_id}'s dt is computed, not set (MuJoCo tasks derive it from the model's timestep "
                          f"and frame skip), so it cannot integrate over a period of {dt:g} s; its own dt is "
                          f"{own_dt:g} s") from None
    if scale_reward:
        scale = dt / own_dt
        return TransformReward(env, lambda reward: float(reward) * scale)
    return env


def realtime_task(env_id: str, hz: float, *, clock: Clock | None = None, scale_reward: bool = True,
                  **make_kwargs: Any) -> RealTime[Any, Any]:
    """:func:`task_at_rate` as a real-time plant stepping at ``hz``."""
    return RealTime(task_at_rate(env_id, hz, scale_reward=scale_reward, **make_kwargs), clock=clock)


def _own_dt(env: gym.Env[Any, Any], remedy: str) -> float:
    dt = getattr(env.unwrapped, "dt", None)
    if dt is None:
        raise ConfigError(f"{_task_name(env)} has no dt (the step its dynamics integrate over): {remedy}")
    return positive_finite(dt, f"{_task_name(env)}'s dt")


def _task_name(env: gym.Env[Any, Any]) -> str:
    return env.spec.id if env.spec else type(env.unwrapped).__name__
