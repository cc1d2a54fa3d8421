"""Real-time control (issue 24): does the control loop keep its period while the learner runs beside it, and what
does that buy against Algorithm 1's sequential updates on a plant that does not wait?

Three parts, each run one at a time on an otherwise idle machine (they measure wall-clock timing):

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

    python bench/realtime_bench.py [--parts bars,jitter,compare] [--quick] [--out bench/results]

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

PARTS = ("bars", "jitter", "compare")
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
        result = (measure_bars(options) if part == "bars" else measure_jitter(options) if part == "jitter"
                  else measure_compare(options, out / "compare"))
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
    (as a run's first episode is), with the run's torch settings, for the block."""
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
                                    batch_size=config.batch_size, learning_starts=1)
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

    def __init__(self) -> None:
        from pe_ddpg.realtime import WallClock

        self.spin = WallClock().spin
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
        rows = "\n".join(f"| {name} | {value} | {bar} | {'met' if met else 'NOT met'} |"
                         for name, value, bar, met in checks)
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
            "| measure | median | bar | |\n| --- | ---: | --- | --- |\n" + rows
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
    return "\n\n".join(sections) + "\n"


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
