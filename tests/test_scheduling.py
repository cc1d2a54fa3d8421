"""The real-time control loop's thread: SCHED_FIFO where the process may take it, a one-line refusal where it may
not, the learner at normal priority, the memory locked, the garbage collector outside the cycle.

The permitted path needs CAP_SYS_NICE or an RLIMIT_RTPRIO (CI runs as root, which has both); it is skipped, saying
so, only where the process truly has neither. The refusal path needs no privilege: a child process is started
without it (prlimit --rtprio=0 and setpriv dropping CAP_SYS_NICE), whatever this one has.
"""

from __future__ import annotations

import csv
import gc
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from pe_ddpg import ReplayBuffer, loop_learner, preset, train
from pe_ddpg.agent import Agent
from pe_ddpg.config import ConfigError
from pe_ddpg.loop_learner import BackgroundLearner
from pe_ddpg.scheduling import ControlThread, SchedulingError, require_realtime_priority, thread_scheduling
from pe_ddpg.stats import BetaSchedule

PRIORITY = 10
PLANT: dict[str, Any] = {"realtime": 0.01, "episodes": 2, "max_episode_steps": 60, "hidden_sizes": (32, 32),
                         "batch_size": 32, "buffer_size": 10_000, "learning_starts": 50, "random_steps": 50,
                         "checkpoint_every": 1}
LINUX = sys.platform.startswith("linux")


def may_take_realtime_priority() -> bool:
    if not LINUX:
        return False
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
    except PermissionError:
        return False
    os.sched_setscheduler(0, *before)
    return True


permitted = pytest.mark.skipif(not may_take_realtime_priority(),
                               reason="this process has neither CAP_SYS_NICE nor an RLIMIT_RTPRIO for SCHED_FIFO")


def locked_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/self/status")


class SchedulingProbe(PendulumEnv):
    """Pendulum that records, at each step, the stepping thread's scheduling, the learner thread's policy, the
    locked memory and the garbage collector's state."""

    seen: ClassVar[list[dict[str, Any]]] = []
    steps = 0

    def step(self, u: np.ndarray) -> Any:
        learners = [thread.native_id for thread in threading.enumerate() if thread.name == "pe_ddpg-learner"]
        SchedulingProbe.seen.append({
            "loop": (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority),
            "learner": [(os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) for tid in learners
                        if tid is not None],
            "locked_kib": locked_kib(), "gc_enabled": gc.isenabled(),
            # (counting the frozen objects walks them all: once an episode is enough)
            "frozen": gc.get_freeze_count() if self.steps == 0 else None})
        self.steps += 1
        return super().step(u)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        self.steps = 0
        return super().reset(seed=seed, options=options)


gym.register(id="pe_ddpg_test/SchedulingProbe-v0", entry_point=SchedulingProbe, max_episode_steps=200)


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


@permitted
def test_the_loop_runs_at_real_time_priority_and_the_learner_at_normal(tmp_path: Path) -> None:
    SchedulingProbe.seen = []
    before = thread_scheduling()
    config = preset("default", **PLANT, env_id="pe_ddpg_test/SchedulingProbe-v0", rt_priority=PRIORITY)
    result = train(config, out=tmp_path / "run", progress=False)
    seen = SchedulingProbe.seen
    assert len(seen) >= 2 * 10
    assert {step["loop"] for step in seen} == {(os.SCHED_FIFO, PRIORITY)}
    # The learner's thread was started before the loop took its priority, so it did not inherit it.
    learner_policies = {policy for step in seen for policy in step["learner"]}
    assert learner_policies == {(os.SCHED_OTHER, 0)}
    assert all(not step["gc_enabled"] and step["frozen"] != 0 for step in seen)
    table = rows(tmp_path / "run")
    assert {float(row["rt_priority"]) for row in table} == {PRIORITY}
    locked = {float(row["memory_locked"]) for row in table}
    assert len(locked) == 1 and result.metrics["memory_locked"] in locked
    # What the run reports as locked is what the kernel counted as locked while it ran.
    assert all((step["locked_kib"] > 0) == bool(result.metrics["memory_locked"]) for step in seen)
    assert result.metrics["rt_priority"] == PRIORITY
    # Everything is put back: this thread's scheduling, the memory, the collector.
    assert thread_scheduling() == before and locked_kib() == 0 and gc.isenabled() and gc.get_freeze_count() == 0


@permitted
def test_the_learner_may_run_at_real_time_priority_below_the_loop(tmp_path: Path) -> None:
    SchedulingProbe.seen = []
    config = preset("default", **PLANT, env_id="pe_ddpg_test/SchedulingProbe-v0", rt_priority=PRIORITY,
                    rt_learner_priority=PRIORITY - 1)
    train(config, out=tmp_path / "run", progress=False)
    assert {step["loop"] for step in SchedulingProbe.seen} == {(os.SCHED_FIFO, PRIORITY)}
    # (the learner sets its own policy when its thread begins: the steps before that may see it unset)
    learner = [tuple(step["learner"]) for step in SchedulingProbe.seen if step["learner"]]
    assert learner[-1] == ((os.SCHED_FIFO, PRIORITY - 1),)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@permitted
def test_a_real_time_learner_rests_for_its_share_of_the_time(monkeypatch: pytest.MonkeyPatch) -> None:
    # A thread that never sleeps under SCHED_FIFO meets the kernel's real-time budget (pe_ddpg.scheduling
    # .rt_work_share); with the share set to a half, the learner's thread uses about half a processor.
    monkeypatch.setattr(loop_learner, "rt_work_share", lambda: 0.5)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(1000, 3, 1, seed=0)
    for _ in range(200):
        buffer.add(rng.standard_normal(3), rng.uniform(-1, 1, 1), -1.0, rng.standard_normal(3), False)
    torch.manual_seed(0)
    learner = BackgroundLearner(Agent(3, 1, hidden_sizes=(64, 64)), buffer, BetaSchedule(0.4, 1000), batch_size=64,
                                learning_starts=1, rt_priority=PRIORITY)
    with learner.running():
        learner.step_taken(200)
        thread = next(thread for thread in threading.enumerate() if thread.name == "pe_ddpg-learner")
        assert thread.ident is not None
        clock = time.pthread_getcpuclockid(thread.ident)
        time.sleep(0.5)
        cpu, wall = time.clock_gettime(clock), time.perf_counter()
        time.sleep(2.0)
        share = (time.clock_gettime(clock) - cpu) / (time.perf_counter() - wall)
    assert learner.updates > 0 and 0.3 < share < 0.65


def test_without_a_priority_the_loop_keeps_its_scheduling_and_the_collector_waits(tmp_path: Path) -> None:
    SchedulingProbe.seen = []
    before = thread_scheduling()
    config = preset("default", **PLANT, env_id="pe_ddpg_test/SchedulingProbe-v0")
    result = train(config, out=tmp_path / "run", progress=False)
    assert {step["loop"] for step in SchedulingProbe.seen} == {(os.sched_getscheduler(0), before.priority)}
    assert all(not step["gc_enabled"] and step["frozen"] != 0 for step in SchedulingProbe.seen)
    assert result.metrics["rt_priority"] == before.priority and result.metrics["memory_locked"] == 0
    assert {float(row["rt_priority"]) for row in rows(tmp_path / "run")} == {float(before.priority)}
    assert gc.isenabled() and gc.get_freeze_count() == 0


@permitted
def test_the_priority_is_the_calling_threads_alone() -> None:
    # Linux sets the policy per thread for pid 0: a thread beside the one that took it keeps its own.
    other_ready, done = threading.Event(), threading.Event()
    other: dict[str, int] = {}

    def beside() -> None:
        other["tid"] = threading.get_native_id()
        other_ready.set()
        done.wait(30)

    thread = threading.Thread(target=beside)
    thread.start()
    try:
        other_ready.wait(30)
        with ControlThread(PRIORITY).running() as scheduling:
            assert (scheduling.policy, scheduling.priority) == ("SCHED_FIFO", PRIORITY)
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getscheduler(other["tid"]) == os.SCHED_OTHER
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        done.set()
        thread.join()


def unprivileged() -> list[str]:
    """A command prefix that runs its command with neither CAP_SYS_NICE nor an RLIMIT_RTPRIO."""
    prefix = ["prlimit", "--rtprio=0:0", "--"] if shutil.which("prlimit") else []
    if may_take_realtime_priority() and os.geteuid() == 0:
        if not (prefix and shutil.which("setpriv")):
            pytest.skip("privileged, and without prlimit and setpriv (util-linux) to start a child without it")
        # Root's capabilities after exec are its bounding set: without CAP_SYS_NICE there, the child lacks it.
        prefix += ["setpriv", "--bounding-set=-sys_nice", "--"]
    return prefix


def test_a_priority_the_process_may_not_take_stops_the_run_before_it_starts(tmp_path: Path) -> None:
    prefix = unprivileged()
    probe = subprocess.run([*prefix, sys.executable, "-c",
                            "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"],
                           capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert "PermissionError" in probe.stderr, "the child was meant to lack the privilege"
    out = tmp_path / "run"
    child = subprocess.run([*prefix, sys.executable, "-m", "pe_ddpg", "train", "--realtime", "0.01",
                            "--rt-priority", str(PRIORITY), "--episodes", "1", "--out", str(out), "--quiet"],
                           capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL, cwd=tmp_path)
    assert child.returncode == 2, child.stderr
    lines = child.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"pe-ddpg: error: rt_priority {PRIORITY}: "), child.stderr
    for advice in ("CAP_SYS_NICE", "prlimit --rtprio", "limits.conf", "chrt -f"):
        assert advice in lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_another_system_is_refused_rather_than_approximated(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    with pytest.raises(SchedulingError, match="on Linux only, not on darwin"):
        require_realtime_priority(PRIORITY)


@pytest.mark.parametrize(("changes", "message"), [
    ({"rt_priority": 10}, "rt_priority: only for a real-time run"),
    ({"realtime": 0.01, "rt_priority": 0}, "from 1 to 99, got 0"),
    ({"realtime": 0.01, "rt_priority": 100}, "from 1 to 99, got 100"),
    ({"realtime": 0.01, "rt_priority": 10, "realtime_learner": "sequential"}, "sequential"),
    ({"realtime": 0.01, "rt_learner_priority": 5}, "only with rt_priority"),
    ({"realtime": 0.01, "rt_priority": 10, "rt_learner_priority": 10}, "below rt_priority"),
])
def test_a_priority_that_cannot_apply_is_a_setting_error(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        preset("default", **changes)
