"""The distributed run on Ray (issue 10): the cost of the hops, collection from a slow plant, the learner's
speed fed from shards, and learning against the single-process loop.

Four parts, each on a local Ray cluster of this machine started for it (loopback only):

1. ``hops``: microseconds per transition pushed to a shard in chunks of 1, 10, 100 and 1000 (the actors' call,
   initial priorities included), and per batch of 64 and 256 sampled from 1, 2 and 4 shards (the learner's
   exact cross-shard sampling, one call per shard), beside the in-process buffer's add(1) and sample(B).
   Rounds are interleaved; medians.
2. ``collection``: Pendulum-v1 waiting 5 ms in every step (bench/slow_plant.py: a 200 Hz plant; the wait is
   a sleep, no CPU), ``--actors 1, 2, 4, 8, 16`` with --free-actors (the learner runs meanwhile, the actors
   never wait): environment steps per second after every actor has started. Bar: at least
   0.8 x N x the one-actor rate up to 8 actors.
3. ``learner``: learner updates per second from shards holding 20,000 transitions, with and without
   prefetching, against the single-process loop's updates per second (its episodes' wall time, one update
   per step); default preset (400-300 networks, batch 256). Bar: with prefetching at least 0.9x.
4. ``learning``: the default preset on Pendulum-v1, the single-process loop against 2 actors (with the
   default ratio_tolerance of 1000 transitions and with --free-actors), 3 seeds: mean return against wall
   time and against environment steps.

    python bench/distributed_bench.py [--parts hops,collection,learner,learning] [--quick] [--out bench/results]

Each part writes distributed_<part>.json; the summary, distributed.md (and distributed_learning.png), is
rebuilt from every JSON present, so parts can run at different times.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))  # this folder's modules, when run as a script or loaded by a test
from machine import describe  # noqa: E402

PARTS = ("hops", "collection", "learner", "learning")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated, of " + ", ".join(PARTS))
    parser.add_argument("--quick", action="store_true", help="tiny sizes and budgets: checks that it runs")
    parser.add_argument("--episodes", type=int, default=40, help="learning: episodes per run")
    parser.add_argument("--seeds", default="0,1,2",
                        help="learning: the seeds to run now (comma-separated); runs of other seeds already in "
                             "distributed_learning.json with the same episodes are kept, so seeds can run apart")
    parser.add_argument("--actor-counts", default="1,2,4,8,16", help="collection: the numbers of actors")
    parser.add_argument("--out", default="runs/bench")
    options, _ = parser.parse_known_args()
    parts = [part.strip() for part in options.parts.split(",") if part.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    # The workers make bench/slow_plant.py's environment: they inherit this path from the driver.
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(BENCH), os.environ.get("PYTHONPATH")]))
    for part in parts:
        started = time.perf_counter()
        result = MEASURE[part](options)
        result["wall_seconds"] = time.perf_counter() - started
        result["machine"] = machine()
        (out / f"distributed_{part}.json").write_text(json.dumps(result, indent=1))
        print(f"{part}: {result['wall_seconds']:.0f} s", file=sys.stderr)
    summary = summarize(out)
    (out / "distributed.md").write_text(summary)
    print(summary)


def machine() -> str:
    return describe(f"ray {ray_version()}")


def ray_version() -> str:
    import ray

    return str(ray.__version__)


def cluster() -> Any:
    """A local cluster on the loopback address, as pe-ddpg train starts one."""
    from pe_ddpg.distributed import import_ray

    ray = import_ray("the benchmark")
    ray.init(address="local", include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
             configure_logging=False)
    return ray


# ---------------------------------------------------------------- 1. hops

def measure_hops(options: argparse.Namespace) -> dict[str, Any]:
    from pe_ddpg import PrioritizedReplayBuffer, preset
    from pe_ddpg.distributed.learner import ShardedReplay
    from pe_ddpg.distributed.shard import Chunk, ReplayShard

    rounds = 2 if options.quick else 5
    calls = 20 if options.quick else 200
    capacity = 100_000
    rng = np.random.default_rng(0)
    ray = cluster()
    try:
        config = preset("default", actors=1, shards=4, buffer_size=4 * capacity)
        shards = [ray.remote(ReplayShard).remote(k, config, 3, 1, k) for k in range(4)]
        ray.get([shard.start.remote(None) for shard in shards], timeout=120)
        for shard in shards:  # full enough that sampling walks a real tree
            ray.get(shard.insert.remote(chunk_of(Chunk, 20_000, rng)), timeout=120)
        local = PrioritizedReplayBuffer(capacity, 3, 1, seed=0)
        filler = chunk_of(Chunk, 20_000, rng)
        local.update_priorities(local.extend(filler.obs, filler.act, filler.reward, filler.next_obs,
                                             filler.terminated), filler.td_errors)
        one = chunk_of(Chunk, 1, rng)
        chunks = {size: chunk_of(Chunk, size, rng) for size in (1, 10, 100, 1000)}
        samplers = {count: ShardedReplay(shards[:count], batch_size=64, prioritized=True,
                                         rng=np.random.default_rng(count), timeout=60, saved_shard=lambda k: None)
                    for count in (1, 2, 4)}
        for sampler in samplers.values():
            sampler.up = [True] * len(sampler.handles)
            sampler.status = ray.get([handle.status.remote() for handle in sampler.handles], timeout=60)

        def push(size: int) -> Callable[[], float]:
            def run() -> float:
                started = time.perf_counter()
                for _ in range(calls):
                    ray.get(shards[0].insert.remote(chunks[size]), timeout=60)
                return (time.perf_counter() - started) / (calls * size)
            return run

        def sample_shards(count: int, batch: int) -> Callable[[], float]:
            def run() -> float:
                sampler = samplers[count]
                sampler.batch_size = batch
                started = time.perf_counter()
                for _ in range(calls):
                    request = sampler.request()
                    assert request is not None and sampler.collect(request, beta=0.4)
                return (time.perf_counter() - started) / calls
            return run

        def local_add() -> float:
            started = time.perf_counter()
            for _ in range(calls * 100):
                local.add(one.obs[0], one.act[0], float(one.reward[0]), one.next_obs[0], False)
            return (time.perf_counter() - started) / (calls * 100)

        def local_sample(batch: int) -> Callable[[], float]:
            def run() -> float:
                started = time.perf_counter()
                for _ in range(calls * 10):
                    local.sample(batch, beta=0.4)
                return (time.perf_counter() - started) / (calls * 10)
            return run

        cases: dict[str, Callable[[], float]] = {"in-process add(1), per transition": local_add}
        cases |= {f"push chunk of {size}, per transition": push(size) for size in (1, 10, 100, 1000)}
        for batch in (64, 256):
            cases[f"in-process sample({batch}), per batch"] = local_sample(batch)
            cases |= {f"sample({batch}) from {count} shard{'s' if count > 1 else ''}, per batch":
                      sample_shards(count, batch) for count in (1, 2, 4)}
        seconds = interleaved(cases, rounds)
    finally:
        ray.shutdown()
    return {"part": "hops", "rounds": rounds, "calls": calls, "seconds": seconds,
            "median_us": {name: 1e6 * statistics.median(values) for name, values in seconds.items()}}


def chunk_of(chunk_type: Any, size: int, rng: np.random.Generator) -> Any:
    obs = rng.standard_normal((size, 3)).astype(np.float32)
    act = rng.uniform(-1, 1, (size, 1)).astype(np.float32)
    return chunk_type(obs, act, rng.standard_normal(size).astype(np.float32), obs, np.zeros(size, np.float32),
                      np.ones(size, np.float32), rng.standard_normal(size))


def interleaved(cases: dict[str, Callable[[], float]], rounds: int) -> dict[str, list[float]]:
    """Every case once per round, the order rotating from round to round."""
    names = list(cases)
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for round_ in range(rounds):
        for name in names[round_ % len(names):] + names[:round_ % len(names)]:
            seconds[name].append(cases[name]())
    return seconds


# ---------------------------------------------------------------- 2. collection

class CollectionClock:
    """An on_episode callback: environment steps per second from the moment every actor has finished an episode
    and the learner has begun (it takes CPU from then on); raises MeasuredError after ``seconds`` of that."""

    class MeasuredError(Exception):
        """Not an error: the measurement is done, and this ends the run."""

    def __init__(self, actors: int, seconds: float) -> None:
        self.actors, self.seconds = actors, seconds
        self.seen: set[float] = set()
        self.start: tuple[float, float] | None = None
        self.last: tuple[float, float] = (0.0, 0.0)

    def __call__(self, record: dict[str, float]) -> None:
        now = (time.perf_counter(), record["total_steps"])
        self.seen.add(record["actor"])
        if self.start is None and len(self.seen) == self.actors and record["updates"] > 0:
            self.start = now
        self.last = now
        if self.start is not None and now[0] - self.start[0] >= self.seconds:
            raise self.MeasuredError

    def rate(self) -> float:
        assert self.start is not None, "not every actor finished an episode"
        return (self.last[1] - self.start[1]) / (self.last[0] - self.start[0])


class Marks(list[tuple[float, float, float, float]]):
    """An on_episode callback: (when, the run's environment steps, the return, the actor) of every episode as it
    ends."""

    def __call__(self, record: dict[str, float]) -> None:
        self.append((time.perf_counter(), record["total_steps"], record["return"], record.get("actor", 0.0)))


def measure_collection(options: argparse.Namespace) -> dict[str, Any]:
    from pe_ddpg import preset, train

    counts = (1, 2) if options.quick else tuple(int(n) for n in options.actor_counts.split(","))
    rates: dict[str, float] = {}
    ray = cluster()
    try:
        for actors in counts:
            # Actors start one after another (Ray starts two worker processes at a time here): timed from the
            # moment every actor has finished an episode and the learner runs, for a while; then the callback
            # ends the run.
            clock = CollectionClock(actors, seconds=3.0 if options.quick else 10.0)
            # Free actors: what the actors can collect, not what one learner on 2 cores can use.
            config = preset("default", env_id="slow_plant:PeDdpgBench/SlowPendulum-v1", actors=actors,
                            ratio_tolerance=None, episodes=10**6, checkpoint_every=10**6)
            with tempfile.TemporaryDirectory() as folder, contextlib.suppress(CollectionClock.MeasuredError):
                train(config, out=Path(folder) / "run", progress=False, on_episode=clock)
            rates[str(actors)] = clock.rate()
            print(f"collection: {actors} actors: {rates[str(actors)]:.0f} steps/s", file=sys.stderr)
    finally:
        ray.shutdown()
    one = rates["1"]
    return {"part": "collection", "steps_per_second": rates,
            "efficiency": {n: rate / (int(n) * one) for n, rate in rates.items()}}


# ---------------------------------------------------------------- 3. learner

# (shards, learner_prefetch) of the learner's runs.
def learner_case(shards: int, prefetch: int) -> str:
    return f"learner, {shards} shard{'s' if shards > 1 else ''}, " \
           f"{f'prefetching {prefetch}' if prefetch else 'no prefetching'}"


def default_prefetch() -> int:
    from pe_ddpg import Config

    return Config().learner_prefetch


def learner_cases() -> list[tuple[int, int]]:
    """(shards, prefetch) pairs: without prefetching, half the default, and the default (the bar's case); or those
    of PE_DDPG_BENCH_LEARNER_CASES, as shards:prefetch,..."""
    default = default_prefetch()
    cases = os.environ.get("PE_DDPG_BENCH_LEARNER_CASES", f"1:0,1:{default // 2},1:{default},2:0,2:{default}")
    return [(int(case.split(":")[0]), int(case.split(":")[1])) for case in cases.split(",")]

def measure_learner(options: argparse.Namespace) -> dict[str, Any]:
    import torch
    from pe_ddpg import Agent, preset, train
    from pe_ddpg.distributed.learner import Learner, ShardedReplay
    from pe_ddpg.distributed.rate_limiter import SampleToInsertRatio
    from pe_ddpg.distributed.shard import Chunk, ReplayShard

    rounds = 1 if options.quick else 5
    updates = 30 if options.quick else 600
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    rng = np.random.default_rng(0)
    config = preset("default", actors=1, shards=2)
    ray = cluster()
    try:
        shards = [ray.remote(ReplayShard).remote(k, config, 3, 1, k) for k in range(2)]
        ray.get([shard.start.remote(None) for shard in shards], timeout=120)
        ray.get([shard.insert.remote(chunk_of(Chunk, 10_000, rng)) for shard in shards], timeout=120)
        agent = Agent.from_config(config, 3, 1)

        def learner(count: int, prefetch: int) -> Callable[[], float]:
            def run() -> float:
                replay = ShardedReplay(shards[:count], batch_size=config.batch_size, prioritized=True,
                                       rng=np.random.default_rng(1), timeout=60, saved_shard=lambda k: None)
                replay.up = [True] * count
                replay.status = ray.get([handle.status.remote() for handle in replay.handles], timeout=60)
                steps = Learner(agent, replay, SampleToInsertRatio(config.batch_size, 1, inserts=10**12),
                                prefetch=prefetch)
                try:
                    done = 0
                    while done < 20:
                        done += steps.step(0.5) is not None
                    started = time.perf_counter()
                    while done < 20 + updates:
                        done += steps.step(0.5) is not None
                    return updates / (time.perf_counter() - started)
                finally:
                    steps.close()
            return run

        def single_process() -> float:
            # The loop of pe_ddpg.train: one environment step and one update per step; its episodes after
            # learning_starts are timed (wall_seconds), so the rate is that of the loop as users run it.
            episodes = 1 + max(2, updates // 200)
            with tempfile.TemporaryDirectory() as folder:
                result = train(preset("default", episodes=episodes, learning_starts=200, random_steps=200,
                                      checkpoint_every=10**6), out=Path(folder) / "run", progress=False)
            timed = result.episodes[1:]
            return sum(row["steps"] for row in timed) / sum(row["wall_seconds"] for row in timed)

        cases = {"single-process loop": single_process}
        cases |= {learner_case(count, prefetch): learner(count, prefetch) for count, prefetch in learner_cases()}
        rates = interleaved(cases, rounds)
    finally:
        ray.shutdown()
    median = {name: statistics.median(values) for name, values in rates.items()}
    return {"part": "learner", "rounds": rounds, "updates_per_second": rates, "median": median,
            "ratio": {name: value / median["single-process loop"] for name, value in median.items()}}


# ---------------------------------------------------------------- 4. learning

def measure_learning(options: argparse.Namespace) -> dict[str, Any]:
    from pe_ddpg import preset, train

    episodes = 3 if options.quick else options.episodes
    seeds = [0] if options.quick else [int(seed) for seed in options.seeds.split(",")]
    contenders = {"single process": {}, "2 actors (ratio tolerance 1000, the default)": {"actors": 2},
                  "2 free actors (--free-actors)": {"actors": 2, "ratio_tolerance": None}}
    earlier = Path(options.out) / "distributed_learning.json"
    kept = json.loads(earlier.read_text()) if earlier.exists() else {}
    curves: dict[str, list[dict[str, Any]]] = {
        name: [run for run in kept.get("curves", {}).get(name, []) if run["seed"] not in seeds]
        if kept.get("episodes") == episodes else [] for name in contenders}
    ray = cluster()  # the distributed runs use it; the single-process ones do not touch it
    try:
        for seed in seeds:
            for name, changes in contenders.items():
                marks = Marks()
                started = time.perf_counter()
                config = preset("default", episodes=episodes, seed=seed, checkpoint_every=10**6, **changes)
                with tempfile.TemporaryDirectory() as folder:
                    result = train(config, out=Path(folder) / "run", progress=False, on_episode=marks)
                curves[name].append({"seed": seed, "seconds": [t - marks[0][0] for t, _, _, _ in marks],
                                     "steps": [s for _, s, _, _ in marks], "returns": [r for _, _, r, _ in marks],
                                     "run_seconds": [time.perf_counter() - started],
                                     "updates": [result.metrics.get("updates", float("nan"))]})
                print(f"learning: {name}, seed {seed}: last 10 {np.mean(result.returns[-10:]):.0f}",
                      file=sys.stderr)
    finally:
        ray.shutdown()
    for runs in curves.values():
        runs.sort(key=lambda run: run["seed"])
    return {"part": "learning", "episodes": episodes, "seeds": len(curves["single process"]), "curves": curves}


MEASURE: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {
    "hops": measure_hops, "collection": measure_collection, "learner": measure_learner,
    "learning": measure_learning}


# ---------------------------------------------------------------- summary

def summarize(out: Path) -> str:
    sections = ["# Distributed benchmark (bench/distributed_bench.py)"]
    found = {part: json.loads((out / f"distributed_{part}.json").read_text()) for part in PARTS
             if (out / f"distributed_{part}.json").exists()}
    if "hops" in found:
        hops = found["hops"]["median_us"]
        sections.append(f"## 1. The Ray hops ({found['hops']['machine']}; medians of {found['hops']['rounds']} "
                        "rounds)\n\n| operation | µs |\n| --- | ---: |\n"
                        + "\n".join(f"| {name} | {value:,.1f} |" for name, value in hops.items()))
    if "collection" in found:
        rates, efficiency = found["collection"]["steps_per_second"], found["collection"]["efficiency"]
        rows = [f"| {n} | {rate:,.0f} | {efficiency[n]:.2f} | "
                f"{'met' if efficiency[n] >= 0.8 else 'NOT met'}{' (bar up to 8)' if int(n) > 8 else ''} |"
                for n, rate in rates.items()]
        sections.append(f"## 2. Collection from a 200 Hz plant ({found['collection']['machine']})\n\n"
                        "| actors | environment steps/s | rate / (N x one actor's) | bar >= 0.8 |\n"
                        "| ---: | ---: | ---: | --- |\n" + "\n".join(rows))
    if "learner" in found:
        learner = found["learner"]
        rows = [f"| {name} | {value:.1f} | {learner['ratio'][name]:.2f} |" for name, value in learner["median"].items()]
        bar_case = learner_case(1, default_prefetch())
        met = learner["ratio"].get(bar_case, 0.0) >= 0.9
        sections.append(f"## 3. Learner updates per second ({learner['machine']}; medians of {learner['rounds']} "
                        "rounds; default preset, batch 256)\n\n| feeding | updates/s | / single-process loop |\n"
                        "| --- | ---: | ---: |\n" + "\n".join(rows)
                        + f"\n\nBar ({bar_case.removeprefix('learner, ')}, the default, >= 0.9x the single-process "
                          "loop): "
                          f"{'met' if met else 'NOT met'}")
    if "learning" in found:
        learning = found["learning"]
        rows = []
        for name, runs in learning["curves"].items():
            last = [float(np.mean(run["returns"][-10:])) for run in runs]
            rows.append(f"| {name} | {statistics.median(last):.0f} ({', '.join(f'{v:.0f}' for v in last)}) | "
                        f"{statistics.median(r['run_seconds'][0] for r in runs):.0f} | "
                        f"{statistics.median(r['updates'][0] for r in runs):.0f} |")
        figure(learning, out / "distributed_learning.png")
        sections.append(f"## 4. Learning, default preset on Pendulum-v1, {learning['episodes']} episodes, "
                        f"{learning['seeds']} seeds ({learning['machine']})\n\n"
                        "| run | mean return of the last 10 episodes, median (each seed) | run seconds (median) | "
                        "learner updates (median) |\n| --- | --- | ---: | ---: |\n" + "\n".join(rows)
                        + "\n\n![return against wall time and steps](distributed_learning.png)")
    return "\n\n".join(sections) + "\n"


def figure(learning: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_time, by_steps) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for (name, runs), color in zip(learning["curves"].items(), ("C0", "C1", "C2"), strict=False):
        for index, run in enumerate(runs):
            label = name if index == 0 else None
            by_time.plot(run["seconds"], run["returns"], color=color, alpha=0.7, label=label)
            by_steps.plot(run["steps"], run["returns"], color=color, alpha=0.7, label=label)
    by_time.set_xlabel("wall seconds since the first episode")
    by_steps.set_xlabel("environment steps")
    by_time.set_ylabel("episode return")
    by_time.legend(loc="best")
    fig.suptitle(f"Pendulum-v1, default preset, {learning['seeds']} seeds each")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
