"""Real-time control (issue 24): does the control loop keep its period while the learner runs beside it, and what
does that buy against Algorithm 1's sequential updates on a plant that does not wait?

Five parts, each run one at a time (they measure wall-clock timing), the first three on an otherwise idle machine:

1. ``bars``: 100 Hz Pendulum-v1 (``--realtime 0.01``), default preset (400-300 networks, batch 256). Rounds
   alternate the learner alone (the background learner on a buffer of 10,000 transitions, no control loop, for
   ``--alone-seconds``) and an asynchronous real-time run of ``--bar-episodes`` episodes (10 s of plant time
   each). Per round: the p99 of |achieved period - 10 ms| and the late steps per 1,000 over the run's steps, and
   the learner's updates per second over the episodes after its first (learning starts 1 s into the first).
   Bars: p99 <= 1 ms, <= 1 late step per 1,000, updates/s >= 0.9x alone (medians over rounds).
2. ``jitter``: what the p99 of part 1 is made of. Rounds alternate 100 Hz Pendulum-v1 driven alone (random
   actions) and beside the background learner of part 1 (acting with its copy of the actor), ``--jitter-seconds``
   each. Per case: the host's steal, the p99 error, and each wait's lateness split into how late the engine's
   wait ended (the OS and the hypervisor) and the time Python then took to get the GIL back (the learner).
3. ``compare``: sequential (Algorithm 1 on the plant: each step waits for its update) against asynchronous, on
   real-time Pendulum at 20 Hz and 100 Hz, minibatch 64, 256 and 1024 (the update's cost), 5 seeds each, the same
   plant time for every run (``--plant-seconds``; an episode is 10 s at any rate): return against plant time,
   the achieved period and the late steps. Each run is a run folder under OUT/compare/; finished runs are kept,
   an unfinished one is done again from its start (timing is not resumable), so the part can stop and go on.
4. ``shared``: the bars' runs on a machine that also runs one busy process (the documented load: a Python busy loop,
   ``BUSY_LOOP``, at normal priority, for the whole part). Rounds rotate five cases: the learner alone, at normal
   and at real-time priority; the real-time run at normal priority; the same run with its control loop at
   real-time priority (``--rt-priority 20``, SCHED_FIFO); and with its learner at real-time priority too
   (``--rt-learner-priority 10``). Per case: the host's steal and /proc/loadavg before and after (the machine is
   shared with other work). Bars, with real-time priority: p99 <= 1 ms, <= 1 late step per 1,000, the largest
   period error under 10 ms, updates/s >= 0.8x the same learner alone under the same load (medians over rounds).
5. ``spikes``: where a single long period comes from. Real-time runs at real-time priority beside the busy process,
   rotated: the garbage collector as Python runs it (automatic, in whichever thread allocates), pe_ddpg's (frozen
   at the start, collected between episodes), and pe_ddpg's with the learner at real-time priority too. Every
   step is timed with the suspects beside it: each garbage collection (its generation and span), each update of
   the learner (the first one's allocations included), each checkpoint, the control thread's page faults in the
   step, and the step's lateness split into the wait's (the OS's) and the wait for the GIL after it.

    python bench/realtime_bench.py [--parts bars,jitter,compare,shared,spikes] [--quick] [--out bench/results]

Each part writes realtime_<part>.json; the summary, realtime.md (and realtime_compare.png), is rebuilt from every
JSON present. Returns are Pendulum's cost per 1/20 s scaled to the rate (pe_ddpg.realtime.task_at_rate), so they
compare across rates and with the task's published returns.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import statistics
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # this folder's modules, however it is loaded
from machine import describe, host_steal

PARTS = ("bars", "jitter", "compare", "shared", "spikes")
BUSY_LOOP = "while True: pass"
"""The shared part's load: one process that keeps one core busy in Python at normal priority."""
RT_PRIORITY = 20
RT_LEARNER_PRIORITY = 10
LOOPS = ("normal", "real-time", "real-time, learner too")
"""The shared part's control loops: at normal priority; at SCHED_FIFO RT_PRIORITY with the learner at normal
priority (--rt-priority alone); and with the learner at SCHED_FIFO RT_LEARNER_PRIORITY too."""
RATES = (20, 100)
BATCHES = (64, 256, 1024)
MODES = ("sequential", "async")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated, of " + ", ".join(PARTS))
    parser.add_argument("--quick", action="store_true", help="tiny budgets: checks that it runs")
    parser.add_argument("--rounds", type=int, default=3,
                        help="bars and jitter: rounds of their two cases, alternated")
    parser.add_argument("--bar-episodes", type=int, default=6, help="bars: episodes per real-time run")
    parser.add_argument("--alone-seconds", type=float, default=20.0, help="bars: seconds of the learner alone")
    parser.add_argument("--jitter-seconds", type=float, default=20.0,
                        help="jitter: seconds of plant time per case (alone, beside the learner) and round")
    parser.add_argument("--plant-seconds", type=float, default=150.0, help="compare: plant time per run")
    parser.add_argument("--spike-episodes", type=int, default=3, help="spikes: episodes per run")
    parser.add_argument("--seeds", type=int, default=5, help="compare: seeds 0 .. N-1")
    parser.add_argument("--rates", default=",".join(map(str, RATES)), help="compare: control rates in Hz")
    parser.add_argument("--batches", default=",".join(map(str, BATCHES)), help="compare: minibatch sizes")
    parser.add_argument("--out", default="bench/results")
    options = parser.parse_args()
    parts = [part.strip() for part in options.parts.split(",") if part.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    for part in parts:
        measure = {"bars": measure_bars, "jitter": measure_jitter, "shared": measure_shared,
                   "spikes": measure_spikes}.get(part)
        result = measure(options) if measure is not None else measure_compare(options, out / "compare")
        (out / f"realtime_{part}.json").write_text(json.dumps(result, indent=1) + "\n")
    summary = summarize(out)
    (out / "realtime.md").write_text(summary)
    print(summary)


def plant_config(hz: float, episodes: int, quick: bool, **changes: Any) -> Any:
    """The default preset on Pendulum-v1 as a real-time plant at ``hz`` (1/hz-second periods)."""
    from pe_ddpg import preset

    tiny = {"hidden_sizes": (32, 32), "batch_size": 32, "max_episode_steps": 50, "learning_starts": 100,
            "random_steps": 100} if quick else {}
    return preset("default", **{**tiny, "realtime": 1.0 / hz, "episodes": episodes, **changes})


# ---------------------------------------------------------------- 1. the bars

@contextmanager
def learner_beside(config: Any) -> Iterator[Any]:
    """The background learner running on a buffer of 10,000 random transitions, past its first updates' warm-up
    (as a run's first episode is), with the run's torch settings and its learner's priority, for the block."""
    import torch
    from pe_ddpg.agent import Agent, torch_settings
    from pe_ddpg.buffers import make_buffer
    from pe_ddpg.loop_learner import BackgroundLearner
    from pe_ddpg.stats import BetaSchedule

    rng = np.random.default_rng(0)
    buffer = make_buffer(config, 3, 1, seed=0)
    count = 10_000
    buffer.extend(rng.standard_normal((count, 3)).astype(np.float32), rng.uniform(-1, 1, (count, 1)).astype(np.float32),
                  -rng.uniform(0, 16, count).astype(np.float32), rng.standard_normal((count, 3)).astype(np.float32),
                  np.zeros(count, np.float32))
    with torch_settings(config.torch_threads, config.flush_denormals):
        torch.manual_seed(0)
        agent = Agent.from_config(config, 3, 1)
        learner = BackgroundLearner(agent, buffer, BetaSchedule(config.beta_start, 100_000),
                                    batch_size=config.batch_size, learning_starts=1,
                                    rt_priority=config.rt_learner_priority)
        with learner.running():
            learner.step_taken(count)
            time.sleep(1.0)
            yield learner


def learner_alone(config: Any, seconds: float) -> float:
    """Updates per second of the background learner with no control loop."""
    with learner_beside(config) as learner:
        start, updates = time.perf_counter(), learner.updates
        time.sleep(seconds)
        return (learner.updates - updates) / (time.perf_counter() - start)


def realtime_run(config: Any, folder: Path) -> dict[str, Any]:
    """One real-time run from scratch in ``folder``: its timing over all its steps and the learner's updates per
    second over the episodes after the first."""
    from pe_ddpg import train

    shutil.rmtree(folder, ignore_errors=True)
    with host_steal() as steal:
        result = train(config, out=folder, progress=False)
    rows = read_rows(folder)
    later = rows[1:] if len(rows) > 1 else rows
    updates = sum(float(row["updates_per_second"]) * float(row["wall_seconds"]) for row in later)
    return {"p99_error_ms": result.metrics["period_error_p99_ms"], "late_per_1000": result.metrics["late_per_1000"],
            "period_median_ms": result.metrics["period_median_ms"], "period_max_ms": result.metrics["period_max_ms"],
            "max_error_ms": result.metrics["period_error_max_ms"], "rt_priority": result.metrics["rt_priority"],
            "memory_locked": result.metrics["memory_locked"],
            "updates_per_second": updates / sum(float(row["wall_seconds"]) for row in later),
            **({"host_steal_percent": steal[0]} if steal else {})}


def measure_bars(options: argparse.Namespace) -> dict[str, Any]:
    import tempfile

    config = plant_config(100, 2 if options.quick else options.bar_episodes, options.quick)
    alone_seconds = 2.0 if options.quick else options.alone_seconds
    rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="pe_ddpg-realtime-bars-") as scratch:
        for index in range(1 if options.quick else options.rounds):
            # Alternating, the order swapped every round: neither contender always runs on a warmer machine.
            cases = [("alone", lambda: learner_alone(config, alone_seconds)),
                     ("async", lambda: realtime_run(config, Path(scratch) / "run"))]
            measured: dict[str, Any] = {}
            for name, case in cases if index % 2 == 0 else cases[::-1]:
                measured[name] = case()
                print(f"bars round {index}: {name} {measured[name]}", file=sys.stderr)
            rounds.append({"alone_updates_per_second": measured["alone"], **measured["async"]})
    medians = {key: statistics.median(round_[key] for round_ in rounds) for key in rounds[0]}
    medians["updates_ratio"] = statistics.median(round_["updates_per_second"] / round_["alone_updates_per_second"]
                                                 for round_ in rounds)
    return {"machine": describe(), "episodes": config.episodes, "rounds": rounds, "median": medians,
            "command": "python bench/realtime_bench.py --parts bars" + (" --quick" if options.quick else "")}


# ---------------------------------------------------------------- 2. where the timing error comes from

class LatenessClock:
    """The default clock (WallClock's wait, in the engine without the GIL), keeping for every wait how late it
    ended in the engine and how late Python had the thread back: the first is the OS's and the hypervisor's
    doing (a sleep that woke past its moment, a busy-wait that lost its core), the rest is the wait for the GIL."""

    def __init__(self, spin: float | None = None) -> None:
        from pe_ddpg.realtime import WallClock

        self.spin = WallClock().spin if spin is None else spin
        self.in_engine: list[float] = []
        self.back_in_python: list[float] = []

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline: float) -> None:
        from pe_ddpg._core import precise_wait

        self.in_engine.append(precise_wait(deadline - time.perf_counter(), self.spin))
        self.back_in_python.append(time.perf_counter() - deadline)


def plant_lateness(seconds: float, learner: Any = None) -> dict[str, Any]:
    """100 Hz Pendulum-v1 driven for ``seconds``, by the learner's acting copy of the actor or, without one, by
    random actions: its timing, and the p99 of each wait's lateness in the engine and of the time taken after it."""
    from pe_ddpg.realtime import RealTime, task_at_rate

    clock = LatenessClock()
    plant = RealTime(task_at_rate("Pendulum-v1", 100), clock=clock)
    rng = np.random.default_rng(0)
    obs, _ = plant.reset(seed=0)
    with host_steal() as steal:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            action = learner.act(obs) if learner is not None else rng.uniform(-1, 1, 1).astype(np.float32)
            obs, _, terminated, truncated, _ = plant.step(action)
            if terminated or truncated:
                obs, _ = plant.reset()
    plant.close()
    timing = plant.timing.summary()
    in_engine, back = np.array(clock.in_engine), np.array(clock.back_in_python)
    return {"steps": plant.timing.steps, "p99_error_ms": 1e3 * timing.p99_error,
            "late_per_1000": timing.late_per_1000, "p99_wait_late_ms": 1e3 * float(np.quantile(in_engine, 0.99)),
            "p99_gil_ms": 1e3 * float(np.quantile(back - in_engine, 0.99)),
            **({"host_steal_percent": steal[0]} if steal else {})}


def measure_jitter(options: argparse.Namespace) -> dict[str, Any]:
    config = plant_config(100, 1, options.quick)
    seconds = 2.0 if options.quick else options.jitter_seconds
    rounds: list[dict[str, Any]] = []

    def beside_the_learner() -> dict[str, Any]:
        with learner_beside(config) as learner:
            return plant_lateness(seconds, learner)

    cases = [("plant alone", lambda: plant_lateness(seconds)), ("beside the learner", beside_the_learner)]
    for index in range(1 if options.quick else options.rounds):
        for name, case in cases if index % 2 == 0 else cases[::-1]:
            rounds.append({"round": index, "case": name, **case()})
            print(f"jitter round {index}: {rounds[-1]}", file=sys.stderr)
    return {"machine": describe(), "seconds": seconds, "rounds": rounds,
            "command": "python bench/realtime_bench.py --parts jitter" + (" --quick" if options.quick else "")}


# ---------------------------------------------------------------- 4. beside a busy process

@contextmanager
def busy_process() -> Iterator[None]:
    """The shared part's load (BUSY_LOOP) running for the block, ended after it."""
    import subprocess

    busy = subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL)
    try:
        time.sleep(0.5)
        yield
    finally:
        busy.kill()
        busy.wait()


def load_average() -> list[float]:
    """The 1-, 5- and 15-minute load averages (/proc/loadavg; empty where there is none)."""
    try:
        return [float(value) for value in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        return []


def with_load(case: Any) -> dict[str, Any]:
    """``case()``'s result with the host's steal over it and the load averages before and after."""
    before = load_average()
    with host_steal() as steal:
        result = case()
    measured = result if isinstance(result, dict) else {"updates_per_second": result}
    return {**measured, "loadavg_before": before, "loadavg_after": load_average(),
            **({"host_steal_percent": steal[0]} if steal else {})}


def measure_shared(options: argparse.Namespace) -> dict[str, Any]:
    import tempfile

    config = plant_config(100, 2 if options.quick else options.bar_episodes, options.quick)
    loops = dict(zip(LOOPS, (config, config.replace(rt_priority=RT_PRIORITY),
                             config.replace(rt_priority=RT_PRIORITY, rt_learner_priority=RT_LEARNER_PRIORITY)),
                     strict=True))
    alone_seconds = 2.0 if options.quick else options.alone_seconds
    rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="pe_ddpg-realtime-shared-") as scratch, busy_process():
        cases = [("alone", lambda: learner_alone(config, alone_seconds)),
                 ("alone, real-time", lambda: learner_alone(loops[LOOPS[2]], alone_seconds))]
        cases += [(name, lambda loop=loop: realtime_run(loop, Path(scratch) / "run")) for name, loop in loops.items()]
        for index in range(1 if options.quick else options.rounds):
            # Rotated: no case always runs first, on a machine that has just been idle or busy.
            measured = {}
            for name, case in cases[index % len(cases):] + cases[:index % len(cases)]:
                measured[name] = with_load(case)
                print(f"shared round {index}: {name} {measured[name]}", file=sys.stderr)
            # Each learner against itself alone at the same priority.
            for name in LOOPS:
                alone = measured["alone, real-time" if name == LOOPS[2] else "alone"]["updates_per_second"]
                measured[name]["updates_ratio"] = measured[name]["updates_per_second"] / alone
            rounds.append({"round": index, **measured})
    medians = {name: {key: statistics.median(round_[name][key] for round_ in rounds)
                      for key in ("p99_error_ms", "late_per_1000", "max_error_ms", "updates_ratio",
                                  "updates_per_second")}
               for name in LOOPS}
    for name in ("alone", "alone, real-time"):
        medians[name] = {"updates_per_second": statistics.median(r[name]["updates_per_second"] for r in rounds)}
    return {"machine": describe(), "episodes": config.episodes, "load": f"python -c {BUSY_LOOP!r}",
            "rt_priority": RT_PRIORITY, "rt_learner_priority": RT_LEARNER_PRIORITY, "rounds": rounds,
            "median": medians,
            "command": "python bench/realtime_bench.py --parts shared" + (" --quick" if options.quick else "")}


# ---------------------------------------------------------------- 5. the spikes

class StepClock(LatenessClock):
    """LatenessClock, keeping also for every wait when it was asked for and when it returned, and the page faults
    the calling thread took since the wait before (RUSAGE_THREAD)."""

    def __init__(self, spin: float) -> None:
        super().__init__(spin)
        self.called: list[float] = []
        self.returned: list[float] = []
        self.faults: list[int] = []
        self._faults = self._thread_faults()

    @staticmethod
    def _thread_faults() -> int:
        import resource

        usage = resource.getrusage(resource.RUSAGE_THREAD)
        return int(usage.ru_minflt + usage.ru_majflt)

    def sleep_until(self, deadline: float) -> None:
        self.called.append(time.perf_counter())
        super().sleep_until(deadline)
        self.returned.append(time.perf_counter())
        faults = self._thread_faults()
        self.faults.append(faults - self._faults)
        self._faults = faults


@contextmanager
def suspects_recorded(collector_ours: bool) -> Iterator[dict[str, Any]]:
    """For the block: every real-time plant's clock a StepClock, and the spans of every garbage collection, update
    and checkpoint; ``collector_ours`` False puts back Python's own collection (automatic, never frozen)."""
    import contextlib
    import gc
    from unittest import mock

    import pe_ddpg.agent
    import pe_ddpg.checkpoint
    import pe_ddpg.realtime
    import pe_ddpg.scheduling

    record: dict[str, Any] = {"clocks": [], "collections": [], "updates": [], "checkpoints": [], "resets": []}
    started: dict[str, float] = {}

    def on_collection(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            started["gc"] = time.perf_counter()
        else:
            record["collections"].append((started.pop("gc", math.nan), time.perf_counter(), info["generation"]))

    spin = pe_ddpg.realtime.WallClock().spin

    def clock() -> StepClock:
        made = StepClock(spin)
        record["clocks"].append(made)
        return made

    def timed(original: Any, key: str) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            begin = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                record[key].append((begin, time.perf_counter()))
        return wrapper

    write = pe_ddpg.checkpoint.write_checkpoint
    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch.object(pe_ddpg.realtime, "WallClock", clock))
        stack.enter_context(mock.patch.object(pe_ddpg.agent.Agent, "update",
                                              timed(pe_ddpg.agent.Agent.update, "updates")))
        stack.enter_context(mock.patch.object(pe_ddpg.realtime.RealTime, "reset",
                                              timed(pe_ddpg.realtime.RealTime.reset, "resets")))
        # Wherever the loop took write_checkpoint from.
        for module in [module for name, module in sys.modules.items() if name.startswith("pe_ddpg")]:
            if getattr(module, "write_checkpoint", None) is write:
                stack.enter_context(mock.patch.object(module, "write_checkpoint", timed(write, "checkpoints")))
        if not collector_ours:
            stack.enter_context(mock.patch.object(pe_ddpg.scheduling, "_collector_between_episodes",
                                                  contextlib.nullcontext))
            stack.enter_context(mock.patch.object(pe_ddpg.scheduling.ControlThread, "between_episodes",
                                                  return_value=None))
        gc.callbacks.append(on_collection)
        try:
            yield record
        finally:
            gc.callbacks.remove(on_collection)


SPIKE_MS = 2.0
"""A step whose period error is above this is a spike: twice the p99 bar."""


def spikes_of(record: dict[str, Any], period: float) -> dict[str, Any]:
    """The steps whose achieved period erred by more than SPIKE_MS, each with the suspects that overlap it."""
    clock: StepClock = record["clocks"][-1]
    returned = clock.returned
    resets = [begin for begin, _ in record["resets"]]
    # A step's achieved period runs from the wait before it to its own, within one episode (an episode's first
    # action is applied at once, without a wait, so a reset between two waits marks the boundary).
    steps = [index for index in range(1, len(returned))
             if not any(returned[index - 1] < reset < returned[index] for reset in resets)]
    in_cycle = [span for span in record["collections"]
                if any(span[0] < returned[index] and span[1] > returned[index - 1] for index in steps)]
    found = []
    for index in steps:
        begin, end = returned[index - 1], returned[index]
        error_ms = 1e3 * abs(end - begin - period)
        if error_ms <= SPIKE_MS:
            continue

        def overlapping(spans: list[tuple[float, ...]], begin: float = begin, end: float = end) -> list[list[float]]:
            return [[round(1e3 * (span[1] - span[0]), 2), *span[2:]] for span in spans
                    if span[0] < end and span[1] > begin]

        found.append({"step": index, "error_ms": round(error_ms, 2),
                      "late_in_the_wait_ms": round(1e3 * clock.in_engine[index], 3),
                      "gil_after_the_wait_ms": round(1e3 * (clock.back_in_python[index] - clock.in_engine[index]), 3),
                      "loop_between_waits_ms": round(1e3 * (clock.called[index] - begin), 3),
                      "page_faults": clock.faults[index],
                      "collections_ms_generation": overlapping(record["collections"]),
                      "first_update": bool(record["updates"]) and begin < record["updates"][0][1]
                      and record["updates"][0][0] < end,
                      "updates_over_5ms": [d for d in overlapping(record["updates"]) if d[0] > 5.0],
                      "checkpoints_ms": overlapping(record["checkpoints"])})
    durations = [1e3 * (end - begin) for begin, end in record["updates"]]
    return {"steps": len(steps), "spikes": found,
            "full_collections_in_cycle_ms": [round(1e3 * (end - begin), 2) for begin, end, generation in in_cycle
                                             if generation == 2],
            "collections_in_cycle": len(in_cycle),
            "collections_between_episodes_ms": [round(1e3 * (end - begin), 2)
                                                 for begin, end, _ in record["collections"]
                                                 if (begin, end, _) not in in_cycle and begin > returned[0]],
            "first_update_ms": round(durations[0], 2) if durations else None,
            "update_p99_ms": round(float(np.quantile(durations, 0.99)), 3) if durations else None,
            "page_faults_p99": float(np.quantile(clock.faults, 0.99)) if clock.faults else None,
            "checkpoints_ms": [round(1e3 * (end - begin), 1) for begin, end in record["checkpoints"]]}


def measure_spikes(options: argparse.Namespace) -> dict[str, Any]:
    import tempfile

    config = plant_config(100, 2 if options.quick else options.spike_episodes, options.quick,
                          rt_priority=RT_PRIORITY)
    rounds: list[dict[str, Any]] = []
    cases = [("collector as Python's", False, config), ("collector between episodes", True, config),
             ("collector between episodes, learner at real-time priority", True,
              config.replace(rt_learner_priority=RT_LEARNER_PRIORITY))]
    with tempfile.TemporaryDirectory(prefix="pe_ddpg-realtime-spikes-") as scratch, busy_process():
        for index in range(1 if options.quick else options.rounds):
            for name, ours, case in cases[index % 3:] + cases[:index % 3]:
                with suspects_recorded(ours) as record:
                    run = with_load(lambda case=case: realtime_run(case, Path(scratch) / "run"))
                rounds.append({"round": index, "case": name, **run, **spikes_of(record, config.realtime)})
                print(f"spikes round {index}: {name} {rounds[-1]}", file=sys.stderr)
    return {"machine": describe(), "episodes": config.episodes, "load": f"python -c {BUSY_LOOP!r}",
            "rt_priority": RT_PRIORITY, "rt_learner_priority": RT_LEARNER_PRIORITY, "spike_ms": SPIKE_MS,
            "rounds": rounds,
            "command": "python bench/realtime_bench.py --parts spikes" + (" --quick" if options.quick else "")}


# ---------------------------------------------------------------- 3. the comparison

def case_name(hz: int, batch: int, mode: str, seed: int) -> str:
    return f"{hz}hz_batch{batch}_{mode}_seed{seed:02d}"


def read_rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


def measure_compare(options: argparse.Namespace, root: Path) -> dict[str, Any]:
    episodes = 2 if options.quick else max(1, round(options.plant_seconds / 10.0))
    rates = [int(value) for value in options.rates.split(",")]
    batches = [int(value) for value in options.batches.split(",")]
    seeds = 1 if options.quick else options.seeds
    runs: dict[str, Any] = {}
    for seed in range(seeds):  # seeds outermost: a part stopped early has every case at the seeds done
        for hz in rates:
            for batch in batches:
                for mode in MODES:
                    name = case_name(hz, batch, mode, seed)
                    folder = root / name
                    done = (folder / "episodes.csv").exists() and len(read_rows(folder)) == episodes
                    if not done:
                        config = plant_config(hz, episodes, options.quick, batch_size=batch, seed=seed,
                                              realtime_learner=mode)
                        print(f"compare: {name}", file=sys.stderr)
                        realtime_run(config, folder)
                    runs[name] = run_summary(folder)
    return {"machine": describe(), "episodes": episodes, "plant_seconds_per_episode": 10.0, "rates": rates,
            "batches": batches, "seeds": seeds, "runs": runs,
            "command": "python bench/realtime_bench.py --parts compare" + (" --quick" if options.quick else "")}


def run_summary(folder: Path) -> dict[str, Any]:
    rows = read_rows(folder)
    return {"returns": [float(row["return"]) for row in rows],
            "period_median_ms": [float(row["period_median_ms"]) for row in rows],
            "period_p99_ms": [float(row["period_p99_ms"]) for row in rows],
            "late_per_1000": [float(row["late_per_1000"]) for row in rows],
            "updates_per_second": [float(row["updates_per_second"]) for row in rows],
            "steps": [int(row["steps"]) for row in rows]}


# ---------------------------------------------------------------- the summary

def summarize(out: Path) -> str:
    sections = ["# Real-time benchmark (bench/realtime_bench.py)"]
    found = {part: json.loads((out / f"realtime_{part}.json").read_text()) for part in PARTS
             if (out / f"realtime_{part}.json").exists()}
    if "bars" in found:
        bars = found["bars"]
        median = bars["median"]
        checks = [("p99 of |achieved period - 10 ms|", f"{median['p99_error_ms']:.3f} ms", "<= 1 ms",
                   median["p99_error_ms"] <= 1.0),
                  ("late steps per 1,000", f"{median['late_per_1000']:.2f}", "<= 1", median["late_per_1000"] <= 1.0),
                  # Each round's two contenders ran side by side: the bar is the median of the rounds' ratios,
                  # which the medians of either column need not give (the machine's pace drifts between rounds).
                  ("learner updates/s, beside the loop / alone (the rounds' ratios)",
                   f"{median['updates_ratio']:.2f}x", ">= 0.9x", median["updates_ratio"] >= 0.9)]
        per_round = "\n".join(
            f"| {index} | {r['p99_error_ms']:.3f} | {r['late_per_1000']:.2f} | {r['period_median_ms']:.4f} | "
            f"{r['period_max_ms']:.2f} | {r['updates_per_second']:.1f} | {r['alone_updates_per_second']:.1f} | "
            f"{r['updates_per_second'] / r['alone_updates_per_second']:.2f}x |"
            + (f" {r['host_steal_percent']:.1f} |" if "host_steal_percent" in r else "")
            for index, r in enumerate(bars["rounds"]))
        stealing = all("host_steal_percent" in r for r in bars["rounds"])
        sections.append(
            f"## 1. The bars: 100 Hz Pendulum-v1, default preset, asynchronous learner ({bars['machine']}; "
            f"medians of {len(bars['rounds'])} rounds of {bars['episodes']} episodes; `{bars['command']}`)\n\n"
            + bar_table(checks)
            + "\n\n| round | p99 error (ms) | late / 1000 | median period (ms) | max period (ms) | updates/s | "
              "alone updates/s | ratio |" + (" host steal (%) |" if stealing else "") + "\n"
            + "| ---: " * (9 if stealing else 8) + "|\n" + per_round
            + ("\n\nHost steal: the share of the machine's processor time that its hypervisor gave to other guests "
               "during the round's real-time run (/proc/stat)." if stealing else ""))
    if "jitter" in found:
        sections.append(jitter_section(found["jitter"]))
    if "compare" in found:
        compare = found["compare"]
        sections.append(compare_section(compare))
        figure(compare, out / "realtime_compare.png")
        sections.append("![return against plant time](realtime_compare.png)")
    if "shared" in found:
        sections.append(shared_section(found["shared"]))
    if "spikes" in found:
        sections.append(spikes_section(found["spikes"]))
    return "\n\n".join(sections) + "\n"


def bar_table(checks: list[tuple[str, str, str, bool]]) -> str:
    """Each measure with its median, its bar and whether it was met."""
    return "| measure | median | bar | |\n| --- | ---: | --- | --- |\n" + "\n".join(
        f"| {name} | {value} | {bar} | {'met' if met else 'NOT met'} |" for name, value, bar, met in checks)


def jitter_section(jitter: dict[str, Any]) -> str:
    rows = "\n".join(
        f"| {r['round']} | {r['case']} | {r.get('host_steal_percent', math.nan):.1f} | {r['p99_error_ms']:.3f} | "
        f"{r['p99_wait_late_ms']:.3f} | {r['p99_gil_ms']:.3f} | {r['late_per_1000']:.2f} | {r['steps']} |"
        for r in jitter["rounds"])
    return (f"## 2. Where the timing error comes from ({jitter['machine']}; {jitter['seconds']:g} s of 100 Hz "
            f"Pendulum-v1 per case; `{jitter['command']}`)\n\n"
            "The plant alone (random actions) and beside the default preset's background learner (acting with its "
            "copy of the actor), alternated. Each wait's lateness is split in two: how late the engine's wait ended "
            "(the OS's and the hypervisor's doing: a sleep that woke past its moment, a busy-wait that lost its "
            "core) and the time Python then took to have the thread back (the wait for the GIL).\n\n"
            "| round | case | host steal (%) | p99 error (ms) | p99 late in the wait (ms) | p99 getting the GIL "
            "back (ms) | late / 1000 | steps |\n" + "| ---: " * 8 + "|\n" + rows)


def shared_section(shared: dict[str, Any]) -> str:
    median = shared["median"]

    def checks(m: dict[str, float]) -> list[tuple[str, str, str, bool]]:
        return [("p99 of |achieved period - 10 ms|", f"{m['p99_error_ms']:.3f} ms", "<= 1 ms",
                 m["p99_error_ms"] <= 1.0),
                ("late steps per 1,000", f"{m['late_per_1000']:.2f}", "<= 1", m["late_per_1000"] <= 1.0),
                ("largest |achieved period - 10 ms|", f"{m['max_error_ms']:.2f} ms", "< 10 ms",
                 m["max_error_ms"] < 10.0),
                ("learner updates/s, beside the loop / alone under the same load (the rounds' ratios)",
                 f"{m['updates_ratio']:.2f}x", ">= 0.8x", m["updates_ratio"] >= 0.8)]

    def load(case: dict[str, Any]) -> str:
        return "/".join(f"{value:.1f}" for value in case["loadavg_before"][:1] + case["loadavg_after"][:1])

    rows = []
    for r in shared["rounds"]:
        for name in ("alone", "alone, real-time"):
            rows.append(f"| {r['round']} | learner {name} | | | | {r[name]['updates_per_second']:.1f} | | "
                        f"{r[name].get('host_steal_percent', math.nan):.2f} | {load(r[name])} |")
        for name in LOOPS:
            c = r[name]
            rows.append(f"| {r['round']} | {name} | {c['p99_error_ms']:.3f} | {c['late_per_1000']:.2f} | "
                        f"{c['max_error_ms']:.2f} | {c['updates_per_second']:.1f} | {c['updates_ratio']:.2f}x | "
                        f"{c.get('host_steal_percent', math.nan):.2f} | {load(c)} |")
    medians = "\n".join(
        f"| {name} | {median[name]['p99_error_ms']:.3f} | {median[name]['late_per_1000']:.2f} | "
        f"{median[name]['max_error_ms']:.2f} | {median[name]['updates_per_second']:.1f} | "
        f"{median[name]['updates_ratio']:.2f}x |" for name in LOOPS)
    bars = "\n\n".join(f"Bars, {name} (medians over rounds):\n\n" + bar_table(checks(median[name]))
                        for name in LOOPS[1:])
    return (f"## 4. Beside a busy process ({shared['machine']}; load: `{shared['load']}` at normal priority; "
            f"{len(shared['rounds'])} rounds of {shared['episodes']} episodes; `{shared['command']}`)\n\n"
            f"The control loop at normal priority; at real-time priority (SCHED_FIFO {shared['rt_priority']}) with "
            "the learner at normal priority (`--rt-priority`); and with the learner at SCHED_FIFO "
            f"{shared['rt_learner_priority']} too (`--rt-learner-priority`). The learner alone, beside the same "
            f"load: {median['alone']['updates_per_second']:.1f} updates/s at normal priority, "
            f"{median['alone, real-time']['updates_per_second']:.1f} at SCHED_FIFO {shared['rt_learner_priority']} "
            "(medians); each loop's learner is compared with itself alone at its own priority.\n\n" + bars
            + "\n\n| control loop | p99 error (ms) | late / 1000 | max error (ms) | updates/s | ratio to alone |\n"
            + "| --- | ---: | ---: | ---: | ---: | ---: |\n" + medians
            + "\n\n| round | case | p99 error (ms) | late / 1000 | max error (ms) | updates/s | ratio | host steal (%) "
              "| 1-min load before/after |\n| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n"
            + "\n".join(rows))


def spikes_section(spikes: dict[str, Any]) -> str:
    rows = []
    for r in spikes["rounds"]:
        found = r["spikes"]
        counts = [("the GIL", sum(s["gil_after_the_wait_ms"] > SPIKE_MS for s in found)),
                  ("the wait", sum(s["late_in_the_wait_ms"] > SPIKE_MS for s in found)),
                  ("the loop", sum(s["loop_between_waits_ms"] > SPIKE_MS for s in found)),
                  ("a collection", sum(bool(s["collections_ms_generation"]) for s in found)),
                  ("the first update", sum(s["first_update"] for s in found)),
                  ("page faults", sum(s["page_faults"] > 0 for s in found))]
        worst = max(found, key=lambda s: s["error_ms"], default=None)
        detail = "none" if worst is None else (
            f"{worst['error_ms']:.1f} ms: wait {worst['late_in_the_wait_ms']:.1f}, GIL "
            f"{worst['gil_after_the_wait_ms']:.1f}, loop {worst['loop_between_waits_ms']:.1f}, faults "
            f"{worst['page_faults']}" + (f", gc {worst['collections_ms_generation']}"
                                         if worst["collections_ms_generation"] else ""))
        between = r["collections_between_episodes_ms"]
        rows.append(f"| {r['round']} | {r['case']} | {r['p99_error_ms']:.3f} | {r['max_error_ms']:.2f} | "
                    f"{len(found)} | {', '.join(f'{name} {count}' for name, count in counts)} | {detail} | "
                    f"{r['collections_in_cycle']} | {max(between) if between else '-'} | {r['first_update_ms']} | "
                    f"{r['updates_per_second']:.1f} | {r.get('host_steal_percent', math.nan):.2f} | "
                    f"{r['loadavg_before'][0]:.1f} |")
    return (f"## 5. Where a long period comes from ({spikes['machine']}; control loop at SCHED_FIFO "
            f"{spikes['rt_priority']}, beside `{spikes['load']}`; {spikes['episodes']} episodes a run; "
            f"`{spikes['command']}`)\n\n"
            f"A spike is a step whose period erred by more than {spikes['spike_ms']:g} ms. Each is counted under "
            "every suspect that overlapped it: a wait for the GIL after the engine's wait of more than that (the "
            "GIL), the engine's wait ending that late (the wait: the OS), the loop's own time between two waits "
            "over it (the loop), a garbage collection, the learner's first update, page faults of the control "
            "thread in the step. The worst spike is given with its parts in ms.\n\n"
            "| round | case | p99 error (ms) | max error (ms) | spikes | overlapping | the worst | collections during "
            "steps | longest collection between episodes (ms) | first update (ms) | updates/s | host steal (%) | "
            "1-min load |\n| ---: | --- | ---: | ---: | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n"
            + "\n".join(rows))


def compare_section(compare: dict[str, Any]) -> str:
    runs = compare["runs"]
    rows = []
    for hz in compare["rates"]:
        for batch in compare["batches"]:
            for mode in MODES:
                seeds = [runs[name] for seed in range(compare["seeds"])
                         if (name := case_name(hz, batch, mode, seed)) in runs]
                if not seeds:
                    continue
                last = [float(np.mean(run["returns"][-3:])) for run in seeds]
                interval = _interval(last)
                updates = statistics.median(statistics.mean(run["updates_per_second"][1:] or [0.0]) for run in seeds)
                rows.append(f"| {hz} | {batch} | {mode} | {len(seeds)} | {statistics.mean(last):.0f} "
                            f"[{interval[0]:.0f}, {interval[1]:.0f}] | "
                            f"{statistics.median(statistics.median(run['period_median_ms']) for run in seeds):.2f} | "
                            f"{statistics.median(max(run['period_p99_ms']) for run in seeds):.2f} | "
                            f"{statistics.median(statistics.mean(run['late_per_1000']) for run in seeds):.1f} | "
                            f"{updates:.0f} |")
    return (f"## 3. Sequential against asynchronous ({compare['machine']}; {compare['episodes']} episodes = "
            f"{compare['episodes'] * compare['plant_seconds_per_episode']:.0f} s of plant time per run; "
            f"`{compare['command']}`)\n\n"
            "| Hz | batch | learner | seeds | return of the last 3 episodes, mean [95% bootstrap] | median period "
            "(ms) | p99 period, worst episode (ms) | late steps / 1000 | updates/s |\n"
            "| ---: | ---: | --- | ---: | --- | ---: | ---: | ---: | ---: |\n" + "\n".join(rows))


def _interval(values: list[float]) -> tuple[float, float]:
    from pe_ddpg.report import bootstrap_interval

    if len(values) < 2:
        return values[0], values[0]
    low, high = bootstrap_interval(np.asarray(values)[:, None],
                                   lambda sample: np.asarray(sample.mean(axis=(-2, -1))), np.random.default_rng(0))
    return float(low), float(high)


def figure(compare: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates, batches = compare["rates"], compare["batches"]
    fig, grid = plt.subplots(len(rates), len(batches), figsize=(4 * len(batches), 3.2 * len(rates)),
                             sharex=True, sharey=True, squeeze=False)
    for row, hz in enumerate(rates):
        for column, batch in enumerate(batches):
            axes = grid[row][column]
            for mode, color in zip(MODES, ("C3", "C0"), strict=True):
                seeds = [compare["runs"][name] for seed in range(compare["seeds"])
                         if (name := case_name(hz, batch, mode, seed)) in compare["runs"]]
                if not seeds:
                    continue
                count = min(len(run["returns"]) for run in seeds)
                returns = np.array([run["returns"][:count] for run in seeds])
                plant_time = compare["plant_seconds_per_episode"] * np.arange(1, count + 1)
                axes.plot(plant_time, returns.mean(axis=0), color=color, label=f"{mode} ({len(seeds)} seeds)")
                axes.fill_between(plant_time, returns.min(axis=0), returns.max(axis=0), color=color, alpha=0.15)
            axes.set_title(f"{hz} Hz, batch {batch}", fontsize=10)
            axes.grid(alpha=0.3)
            if row == len(rates) - 1:
                axes.set_xlabel("plant time (s)")
            if column == 0:
                axes.set_ylabel("episode return")
    grid[0][0].legend(loc="best", fontsize=8)
    fig.suptitle("Real-time Pendulum-v1, default preset: mean over seeds, band from the lowest to the highest seed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
