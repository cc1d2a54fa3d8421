"""The real-time plant model against the bare task, step for step, on a manual clock: an on-time agent sees the task
unchanged, a late one costs exactly the periods it missed; Pendulum-v1 at 100 Hz; one short run on the wall clock."""

from __future__ import annotations

import math
import time
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from pe_ddpg.config import ConfigError
from pe_ddpg.errors import RunError
from pe_ddpg.realtime import (
    PROBE_STEPS,
    ManualClock,
    RealTime,
    Timing,
    WallClock,
    realtime_task,
    task_at_rate,
)

PERIOD = 0.05  # Pendulum-v1's own dt
THINKING = 0.03  # an agent's compute time well within the period


def torques(count: int, seed: int = 7) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-2.0, 2.0, (1,)).astype(np.float32) for _ in range(count)]


def pendulum_pair(seed: int = 3) -> tuple[RealTime[Any, Any], gym.Env[Any, Any], ManualClock]:
    """Pendulum-v1 in real time on a manual clock and the bare task, both reset with ``seed``."""
    # Started at 10 s, where adding a period to a boundary rounds up: a call one period after the boundary lands a
    # hair past the next one, and must still be on time.
    clock = ManualClock(start=10.0)
    plant = RealTime(gym.make("Pendulum-v1"), clock=clock)
    bare = gym.make("Pendulum-v1")
    plant_start, _ = plant.reset(seed=seed)
    bare_start, _ = bare.reset(seed=seed)
    assert np.array_equal(plant_start, bare_start)
    return plant, bare, clock


def test_an_on_time_agent_sees_the_task_unchanged_at_the_fixed_rate() -> None:
    plant, bare, clock = pendulum_pair()
    assert plant.period == PERIOD
    for episode in range(2):
        if episode:
            clock.advance(3.0)  # time between episodes is not the agent being late
            assert np.array_equal(plant.reset(seed=11)[0], bare.reset(seed=11)[0])
        first_action_at = clock.now()
        for step, action in enumerate(torques(200, seed=episode)):
            if step:
                clock.advance(THINKING)
            got = plant.step(action)
            expected = bare.step(action)
            assert np.array_equal(got[0], expected[0])
            assert got[1:4] == expected[1:4]
            assert got[4] == {**expected[4], "late_periods": 0}
            assert clock.now() == pytest.approx(first_action_at + step * PERIOD, abs=1e-9)
        assert got[3]  # the same time limit ended both
    summary = plant.timing.summary()
    assert (summary.steps, summary.late_steps, summary.late_periods) == (400, 0, 0)
    assert summary.max_error < 1e-9
    assert plant.timing.late_steps == 0


@pytest.mark.parametrize(("thinking", "missed"), [(PERIOD, 0), (0.07, 1), (0.12, 2), (0.26, 5)])
def test_a_late_agent_costs_exactly_the_periods_it_missed(thinking: float, missed: int) -> None:
    plant, bare, clock = pendulum_pair()
    actions = torques(8)
    agent_output = np.zeros(1, np.float32)  # the agent writes every action into this one array

    def act(action: np.ndarray) -> tuple[Any, ...]:
        agent_output[:] = action
        return plant.step(agent_output)

    for step, action in enumerate(actions[:4]):
        if step:
            clock.advance(THINKING)
        act(action)
        bare.step(action)
    boundary = clock.now() + PERIOD  # the fourth action was applied at a boundary, just now
    clock.advance(thinking)
    observation, reward, terminated, truncated, info = act(actions[4])

    expected_reward = 0.0  # summed in the order the plant collects it
    for _ in range(missed):  # the plant kept the fourth action in force at every boundary it passed
        expected_reward += float(bare.step(actions[3])[1])
    expected = bare.step(actions[4])
    expected_reward = expected_reward + float(expected[1]) if missed else float(expected[1])
    assert np.array_equal(observation, expected[0])
    assert np.array_equal(plant.unwrapped.state, bare.unwrapped.state)  # type: ignore[attr-defined]
    assert (reward, terminated, truncated, info["late_periods"]) == (expected_reward, False, False, missed)
    # Applied at the next boundary of the episode's grid, which the late call did not move.
    assert clock.now() == pytest.approx(boundary + missed * PERIOD, abs=1e-9)
    assert plant.timing.achieved_periods[-1] == pytest.approx((missed + 1) * PERIOD, abs=1e-9)
    assert (plant.timing.late_steps, plant.timing.late_periods) == ((1, missed) if missed else (0, 0))

    for action in actions[5:]:  # and on time again, it is on the bare task's trajectory
        clock.advance(THINKING)
        assert np.array_equal(act(action)[0], bare.step(action)[0])
    assert list(plant.timing.late_periods_per_step) == [0, 0, 0, 0, missed, 0, 0, 0]


@pytest.mark.parametrize(("env_id", "flag"), [("toy_envs:PeDdpgTest/CountTo7-v0", 2),
                                              ("toy_envs:PeDdpgTest/Count-v0", 3)])
def test_an_episode_ending_in_missed_periods_returns_that_ending(env_id: str, flag: int) -> None:
    # Count: the state is the step number t and step t's reward is t. CountTo7 terminates at step 7; Count is
    # truncated by its time limit at step 10. Step 4 is the agent's last on time; it comes back 10 periods later.
    clock = ManualClock()
    plant = RealTime(gym.make(env_id), period=PERIOD, clock=clock)
    plant.reset(seed=0)
    for _ in range(4):
        plant.step(np.zeros(1, np.float32))
        clock.advance(THINKING)
    clock.advance(10 * PERIOD)
    called_at = clock.now()
    result = plant.step(np.zeros(1, np.float32))
    end = 7 if flag == 2 else 10
    assert result[0][0] == end
    assert result[1] == sum(range(5, end + 1))
    assert result[flag] and not result[5 - flag]
    assert result[4]["late_periods"] == end - 4
    assert clock.now() == called_at  # returned at once: the episode has ended, nothing waits for a boundary
    assert math.isnan(plant.timing.achieved_periods[-1])  # the agent's action was never applied

    clock.advance(5.0)
    assert plant.reset(seed=1)[0][0] == 0
    assert plant.step(np.zeros(1, np.float32))[4]["late_periods"] == 0  # a new episode starts its own grid
    assert plant.timing.late_steps == 1


@pytest.mark.parametrize("period", [0, 0.0, -0.01, math.nan, math.inf, -math.inf])
def test_a_period_that_cannot_be_kept_is_refused(period: float) -> None:
    with pytest.raises(ConfigError, match=rf"^period must be a finite number above 0, got {period!r}$"):
        RealTime(gym.make("Pendulum-v1"), period=period, clock=ManualClock())


@pytest.mark.parametrize("hz", [0, -20.0, math.nan, math.inf])
def test_a_rate_that_cannot_be_kept_is_refused(hz: float) -> None:
    with pytest.raises(ConfigError, match=rf"^hz must be a finite number above 0, got {hz!r}$"):
        task_at_rate("Pendulum-v1", hz)


def test_a_task_without_a_dt_needs_a_period() -> None:
    with pytest.raises(ConfigError, match=r"^PeDdpgTest/Count-v0 has no dt .*give the real-time period$"):
        RealTime(gym.make("toy_envs:PeDdpgTest/Count-v0"), clock=ManualClock())
    with pytest.raises(ConfigError, match=r"^PeDdpgTest/Count-v0 has no dt .*only the rate of a task that integrates "
                                          r"with one can be changed$"):
        task_at_rate("toy_envs:PeDdpgTest/Count-v0", 100)


def test_a_mujoco_task_runs_at_its_own_dt_which_cannot_be_changed() -> None:
    env = gym.make("InvertedPendulum-v5")
    own_dt = float(env.unwrapped.dt)  # type: ignore[attr-defined]
    assert own_dt > 0 and RealTime(env, clock=ManualClock()).period == own_dt
    env.close()
    with pytest.raises(ConfigError, match=r"^InvertedPendulum-v5's dt is computed, not set .*cannot integrate over a "
                                          r"period of 0.01 s; its own dt is 0.04 s$"):
        task_at_rate("InvertedPendulum-v5", 100)


class SteppingTakes(gym.Env[np.ndarray, np.ndarray]):
    """A task whose own step takes ``seconds`` of the manual clock's time."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, clock: ManualClock, seconds: float) -> None:
        self.clock, self.seconds = clock, seconds

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.clock.advance(self.seconds)
        return np.zeros(1, np.float32), 0.0, False, False, {}


def test_a_task_slower_than_the_period_is_refused_in_its_first_steps() -> None:
    clock = ManualClock()
    plant = RealTime(SteppingTakes(clock, 0.08), period=PERIOD, clock=clock)
    plant.reset(seed=0)
    # Every call after the first is late by the task's own time, and its missed periods are task steps too: the
    # first three calls make 1, 1 + 1 and 2 + 1 task steps, and the fourth reaches the tenth in its missed periods.
    for _ in range(3):
        plant.step(np.zeros(1, np.float32))
    assert plant.task_step_time is None and plant.timing.late_periods == 3
    assert PROBE_STEPS == 10
    with pytest.raises(RunError, match=r"^SteppingTakes takes 80 ms per step \(median of its first 10\), "
                                          r"not less than the real-time period of 50 ms: the plant cannot keep its "
                                          r"rate$"):
        plant.step(np.zeros(1, np.float32))
    assert plant.task_step_time == pytest.approx(0.08)


def test_a_task_faster_than_the_period_runs_and_its_step_time_is_kept() -> None:
    clock = ManualClock()
    plant = RealTime(SteppingTakes(clock, 0.02), period=PERIOD, clock=clock)
    plant.reset(seed=0)
    for step in range(2 * PROBE_STEPS):
        assert plant.task_step_time is None or step >= PROBE_STEPS
        clock.advance(0.025)  # 0.02 of task step and 0.025 of thinking: on time
        plant.step(np.zeros(1, np.float32))
    assert plant.task_step_time == pytest.approx(0.02)
    assert plant.timing.late_steps == 0


def test_the_timing_summary_over_a_known_sequence() -> None:
    timing = Timing(PERIOD)
    empty = timing.summary()
    assert (empty.steps, empty.late_steps) == (0, 0)
    assert math.isnan(empty.median_error) and math.isnan(empty.max_error) and math.isnan(empty.late_per_1000)
    for achieved, late in [(math.nan, 0), (0.051, 0), (0.049, 0), (0.052, 0), (0.15, 2), (math.nan, 1)]:
        timing.record(achieved, late)
    run = timing.summary()
    assert (run.steps, run.late_steps, run.late_periods) == (6, 2, 3)
    assert run.late_per_1000 == pytest.approx(1000 / 3)
    errors = [0.001, 0.001, 0.002, 0.1]
    assert run.median_error == pytest.approx(np.median(errors))
    assert run.p99_error == pytest.approx(np.percentile(errors, 99))
    assert run.max_error == pytest.approx(0.1)
    later = timing.summary(since=2)
    assert (later.steps, later.late_steps) == (4, 2)
    assert later.median_error == pytest.approx(np.median(errors[1:]))


def test_pendulum_at_its_own_rate_is_pendulum() -> None:
    native, bare = task_at_rate("Pendulum-v1", 20), gym.make("Pendulum-v1")
    assert native.unwrapped.dt == 0.05  # type: ignore[attr-defined]
    assert native.spec is not None and native.spec.max_episode_steps == 200
    assert np.array_equal(native.reset(seed=5)[0], bare.reset(seed=5)[0])
    for action in torques(50):
        got, expected = native.step(action), bare.step(action)
        assert np.array_equal(got[0], expected[0]) and got[1:] == expected[1:]


def test_pendulum_at_100_hz_lasts_the_same_plant_time_with_rewards_per_plant_time() -> None:
    fast = task_at_rate("Pendulum-v1", 100)
    assert fast.unwrapped.dt == 0.01  # type: ignore[attr-defined]
    fast.reset(seed=0)
    steps = 0
    truncated = False
    while not truncated:
        _, _, _, truncated, _ = fast.step(np.zeros(1, np.float32))
        steps += 1
    assert steps == 1000 and steps * 0.01 == pytest.approx(200 * 0.05)

    unscaled = task_at_rate("Pendulum-v1", 100, scale_reward=False)
    for env in (fast, unscaled):
        env.reset(seed=0)
        env.unwrapped.state = np.array([2.0, -1.0])  # type: ignore[attr-defined]
    assert fast.step(np.ones(1, np.float32))[1] == pytest.approx(0.2 * float(unscaled.step(np.ones(1, np.float32))[1]))

    plant = realtime_task("Pendulum-v1", 100, clock=ManualClock())
    assert plant.period == 0.01 and plant.unwrapped.dt == 0.01  # type: ignore[attr-defined]


def fall(dt: float, steps: int, state: tuple[float, float]) -> np.ndarray:
    """Pendulum's (theta, theta dot) after ``steps`` of ``dt`` with no torque (theta 0 is upright)."""
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.dt = dt  # type: ignore[attr-defined]
    env.unwrapped.state = np.array(state)  # type: ignore[attr-defined]
    for _ in range(steps):
        env.step(np.zeros(1, np.float32))
    return np.asarray(env.unwrapped.state)  # type: ignore[attr-defined]


def test_pendulum_integrates_the_same_fall_at_a_finer_dt() -> None:
    # Pendulum steps by semi-implicit Euler: w += h * a(theta), theta += h * w, with a = 15 sin(theta) here (3g/2l).
    # Its one-step error in theta is h^2/2 * a to leading order and in w h^2/2 * 15 cos(theta) * w; five steps of
    # k = h/5 leave a fifth of it, so over h = 0.05 from (1.0, 0.5) the two rates differ by 0.8 * h^2/2 times those:
    # 0.0126 rad and, with w at most 1.2 on the way, 0.0092 rad/s. The bounds add 20% for the higher-order terms.
    start = (1.0, 0.5)
    coarse, fine = fall(0.05, 1, start), fall(0.01, 5, start)
    assert abs(coarse[0] - fine[0]) < 0.015
    assert abs(coarse[1] - fine[1]) < 0.011
    # And the finer dt is closer to the fall itself (2000 steps of 25 us): a first-order method's error shrinks
    # with its step, by about 5 here; at least 3 is asked.
    exact = fall(0.05 / 2000, 2000, start)
    assert np.all(np.abs(fine - exact) < np.abs(coarse - exact) / 3)


def test_on_the_wall_clock_the_plant_never_runs_ahead_of_its_period() -> None:
    clock = WallClock()
    deadline = clock.now() + 0.002
    clock.sleep_until(deadline)
    assert clock.now() >= deadline
    clock.sleep_until(deadline - 1.0)  # a deadline in the past returns at once, without raising

    period, steps = 0.01, 10
    plant = RealTime(gym.make("Pendulum-v1"), period=period)
    plant.reset(seed=0)
    started = time.perf_counter()
    for _ in range(steps):
        plant.step(np.zeros(1, np.float32))
    # The n-th action waits for the n-th boundary after the first, whatever the scheduler did.
    assert time.perf_counter() - started >= (steps - 1) * period
    assert plant.timing.steps == steps and len(plant.timing.achieved_periods) == steps


def test_the_engines_precise_wait_waits_and_refuses_what_it_cannot() -> None:
    from pe_ddpg._core import precise_wait

    started = time.perf_counter()
    late = precise_wait(0.02, 0.005)
    elapsed = time.perf_counter() - started
    assert elapsed >= 0.02  # never early (how late is the benchmark's to measure)
    # What it reports is measured inside the call, so no more than the caller measures after it.
    assert late >= 0.0 and 0.02 + late <= elapsed + 1e-6
    started = time.perf_counter()
    assert precise_wait(-1.0, 0.001) == 1.0  # a moment a second ago: at once, a second late
    assert precise_wait(0.0, 0.0) == 0.0
    assert time.perf_counter() - started < 5.0  # at once (the bound only catches a wait for the absolute value)
    for seconds, spin, message in ((math.nan, 0.001, "seconds must be a number up to a week, got nan"),
                                   (1e9, 0.001, "seconds must be a number up to a week"),
                                   (0.01, -1.0, r"spin must be a number of seconds in \[0, a week\], got -1.0"),
                                   (0.01, math.nan, "spin must be")):
        with pytest.raises(ValueError, match=message):
            precise_wait(seconds, spin)
