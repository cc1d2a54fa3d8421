"""Replay-buffer benchmark: pe_ddpg against the prioritized buffers users would pick instead.

One command runs it all (see bench/README.md; ``bash bench/run.sh`` also sets up
the peers' venv first)::

    python bench/replay_bench.py            # the full run: a few minutes
    python bench/replay_bench.py --quick    # under a minute: fewer sizes and rounds

For every library (pe_ddpg, cpprb, TorchRL, Tianshou and our numpy sum tree,
bench/numpy_per.py), on the same workload: Pendulum shapes (obs 3, act 1) and
Humanoid shapes (obs 376, act 17); capacity 1e4, 1e5, 1e6; batch 64, 256, 1024;
alpha 0.6, beta 0.4; every buffer full, with random priorities, before timing.
Operations: add(1) from numpy rows, extend(1000), sample(B) (every field, the
weights and the indices), update_priorities(B), and the training step
sample(B) -> update_priorities(B) -> add(1). Each library is timed in the same
process, round by round (the order rotates every round) so that drift on a
noisy machine hits all alike; a timed repetition runs the operation many times
and reports the time per call; the table gives the median over rounds, the
JSON also the quartiles and every repetition. Peak memory of a full buffer
(1e6, Pendulum) is measured in a child process per library.

Outputs: a markdown table on stdout, ``replay.json`` and ``replay_step.png``
(time per training step against capacity, log-log) in ``--out`` (``--name``
changes the ``replay`` in both names).

pe_ddpg's own prioritization variants are rows of their own, asked for by
name and never counted as its peers: ``pe_ddpg_rank`` (rank-based),
``pe_ddpg_lap`` (LAP's priority rule, sampled with beta = 0) and
``pe_ddpg_uniform`` (the uniform buffer, which PAL samples from); their
brackets are the ratio to proportional pe_ddpg::

    python bench/replay_bench.py --libraries pe_ddpg,pe_ddpg_rank,pe_ddpg_lap,pe_ddpg_uniform --name replay_variants
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import replay_adapters  # noqa: E402
from replay_adapters import ADAPTERS, BETA, VARIANTS, Adapter, UnavailableError  # noqa: E402

ALPHA = 0.6
SHAPES = {"pendulum": (3, 1), "humanoid": (376, 17)}
PEERS_ORDER = ["pe_ddpg", "cpprb", "torchrl", "tianshou", "numpy"]
LIBRARY_ORDER = PEERS_ORDER + list(VARIANTS)  # the variants only when asked for
EXTEND_ROWS = 1000
FILL_CHUNK = 10_000
TD_POOL = 61  # TD-error arrays cycled through (a prime: never in step with the token pool)
TOKEN_POOL = 16  # sampled batches whose priorities the update benchmark sets
ROW_POOL = 256  # single transitions cycled through by add


# ---------------------------------------------------------------------- options


@dataclass
class Options:
    libraries: list[str]
    shapes: list[str]
    capacities: list[int]
    batches: list[int]
    rounds: int
    target_s: float
    memory: bool
    memory_capacity: int
    out: Path
    seed: int
    quick: bool
    max_memory_gb: float | None
    ops: list[str] = field(default_factory=lambda: ["add", "extend", "sample", "update", "step"])
    name: str = "replay"


def _int_list(text: str) -> list[int]:
    return [int(float(item)) for item in text.split(",") if item]


def _str_list(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def parse_args(argv: list[str] | None = None) -> Options:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="under a minute: pendulum, capacities 1e4 and 1e6, batches 64 and 256, 3 rounds",
    )
    parser.add_argument(
        "--libraries",
        type=_str_list,
        default=None,
        help=f"comma-separated, from {','.join(LIBRARY_ORDER)} (default: {','.join(PEERS_ORDER)})",
    )
    parser.add_argument("--shapes", type=_str_list, default=None, help="pendulum,humanoid (default: both)")
    parser.add_argument("--capacities", type=_int_list, default=None, help="e.g. 1e4,1e5,1e6 (the default)")
    parser.add_argument("--batches", type=_int_list, default=None, help="e.g. 64,256,1024 (the default)")
    parser.add_argument(
        "--ops", type=_str_list, default=None, help="add,extend,sample,update,step (default: all)"
    )
    parser.add_argument("--rounds", type=int, default=None, help="timed rounds (default 7; quick 3)")
    parser.add_argument(
        "--target-ms",
        type=float,
        default=None,
        help="length of one timed repetition in ms (default 20; quick 4)",
    )
    parser.add_argument(
        "--no-memory", dest="memory", action="store_false", help="skip the memory measurement"
    )
    parser.add_argument(
        "--memory-capacity",
        type=lambda s: int(float(s)),
        default=1_000_000,
        help="capacity of the pendulum buffer whose memory is measured (default 1e6)",
    )
    parser.add_argument(
        "--max-memory-gb",
        type=float,
        default=None,
        help="buffers alive at once may take this much (default: 70%% of MemAvailable)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=HERE.parent / "runs" / "bench",
        help="folder for replay.json and replay_step.png (default: runs/bench)",
    )
    parser.add_argument(
        "--name", default="replay", help="NAME.json and NAME_step.png instead of replay.json and replay_step.png"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--memory-child", help=argparse.SUPPRESS
    )  # internal: one library's memory, in a child
    args = parser.parse_args(argv)
    if args.memory_child:
        _memory_child(args.memory_child, args.memory_capacity, args.seed)
        raise SystemExit(0)
    quick = args.quick
    libraries = args.libraries or list(PEERS_ORDER)
    unknown = [name for name in libraries if name not in ADAPTERS]
    if unknown:
        parser.error(f"unknown libraries {unknown}; choose from {LIBRARY_ORDER}")
    shapes = args.shapes or (["pendulum"] if quick else list(SHAPES))
    bad = [s for s in shapes if s not in SHAPES]
    if bad:
        parser.error(f"unknown shapes {bad}; choose from {list(SHAPES)}")
    ops = args.ops or ["add", "extend", "sample", "update", "step"]
    if any(op not in ("add", "extend", "sample", "update", "step") for op in ops):
        parser.error(f"unknown operations in {ops}")
    return Options(
        libraries=[name for name in LIBRARY_ORDER if name in libraries],
        shapes=shapes,
        capacities=args.capacities or ([10_000, 1_000_000] if quick else [10_000, 100_000, 1_000_000]),
        batches=args.batches or ([64, 256] if quick else [64, 256, 1024]),
        rounds=args.rounds or (3 if quick else 7),
        target_s=(args.target_ms or (4.0 if quick else 20.0)) / 1000.0,
        memory=args.memory,
        memory_capacity=args.memory_capacity,
        out=args.out,
        seed=args.seed,
        quick=quick,
        max_memory_gb=args.max_memory_gb,
        ops=ops,
        name=args.name,
    )


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------- data


@dataclass
class Workload:
    """Everything every library is fed, made once per shape from one seed."""

    obs_dim: int
    act_dim: int
    fill: tuple[np.ndarray, ...]  # FILL_CHUNK rows, reused for every chunk of the fill
    rows: list[tuple[Any, ...]]  # single transitions for add: (obs, act, float, next_obs, bool)
    chunks: list[tuple[np.ndarray, ...]]  # EXTEND_ROWS-row batches for extend
    td: dict[int, list[np.ndarray]]  # batch size -> TD_POOL signed float32 TD-error arrays


def _td_errors(rng: np.random.Generator, n: int) -> np.ndarray:
    # Signed, spanning orders of magnitude, as TD errors do.
    return (rng.standard_normal(n) * np.exp(rng.standard_normal(n))).astype(np.float32)


def _transitions(rng: np.random.Generator, n: int, obs_dim: int, act_dim: int) -> tuple[np.ndarray, ...]:
    return (
        rng.standard_normal((n, obs_dim), dtype=np.float32),
        rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rng.standard_normal(n, dtype=np.float32),
        rng.standard_normal((n, obs_dim), dtype=np.float32),
        (rng.random(n) < 0.005).astype(np.float32),
    )


def make_workload(
    obs_dim: int, act_dim: int, batches: list[int], seed: int, fill_rows: int = FILL_CHUNK
) -> Workload:
    rng = np.random.default_rng(seed)
    fill = _transitions(rng, fill_rows, obs_dim, act_dim)
    o, a, r, n, t = _transitions(rng, ROW_POOL, obs_dim, act_dim)
    rows = [(o[i].copy(), a[i].copy(), float(r[i]), n[i].copy(), bool(t[i])) for i in range(ROW_POOL)]
    chunks = [_transitions(rng, EXTEND_ROWS, obs_dim, act_dim) for _ in range(4)]
    td = {b: [_td_errors(rng, b) for _ in range(TD_POOL)] for b in batches}
    return Workload(obs_dim, act_dim, fill, rows, chunks, td)


def fill_buffer(adapter: Adapter, capacity: int, work: Workload, seed: int) -> None:
    """Fills every slot (chunk by chunk, so no large temporaries), then gives every slot a random priority."""
    done = 0
    while done < capacity:
        n = min(FILL_CHUNK, capacity - done, len(work.fill[0]))
        adapter.extend(*(column[:n] for column in work.fill))
        done += n
    rng = np.random.default_rng(seed + 1)
    for start in range(0, capacity, FILL_CHUNK):
        slots = np.arange(start, min(start + FILL_CHUNK, capacity), dtype=np.int64)
        adapter.set_priorities(slots, _td_errors(rng, len(slots)))
    if len(adapter) != capacity:
        raise RuntimeError(f"{adapter.name}: holds {len(adapter)} transitions after the fill, not {capacity}")


# ---------------------------------------------------------------------- timing


def _op_runner(
    adapter: Adapter, op: str, batch: int, work: Workload, tokens: list[Any]
) -> Callable[[int, int], None]:
    """A loop running `op` n times, starting at pool position i; the loops are written out so that
    the harness adds the same few tens of nanoseconds per call to every library."""
    rows, chunks = work.rows, work.chunks
    td = work.td.get(batch)
    if op == "add":
        add = adapter.add

        def run(i: int, n: int) -> None:
            for k in range(i, i + n):
                o, a, r, no, t = rows[k % ROW_POOL]
                add(o, a, r, no, t)
    elif op == "extend":
        extend = adapter.extend

        def run(i: int, n: int) -> None:
            for k in range(i, i + n):
                extend(*chunks[k % 4])
    elif op == "sample":
        sample = adapter.sample

        def run(i: int, n: int) -> None:
            for _ in range(n):
                sample(batch, BETA)
    elif op == "update":
        update, pool = adapter.update_token, TOKEN_POOL

        def run(i: int, n: int) -> None:
            for k in range(i, i + n):
                update(tokens[k % pool], td[k % TD_POOL])  # type: ignore[index]
    elif op == "step":
        sample, token, update, add = adapter.sample, adapter.token, adapter.update_token, adapter.add

        def run(i: int, n: int) -> None:
            for k in range(i, i + n):
                batch_ = sample(batch, BETA)
                update(token(batch_), td[k % TD_POOL])  # type: ignore[index]
                o, a, r, no, t = rows[k % ROW_POOL]
                add(o, a, r, no, t)
    else:
        raise ValueError(op)
    return run


@dataclass
class Cell:
    """One (library, operation) series in one (shape, capacity) group."""

    library: str
    op: str
    batch: int | None
    run: Callable[[int, int], None]
    prepare: Callable[[], None] | None = None  # untimed, before every repetition
    iterations: int = 1
    position: int = 0
    times: list[float] = field(default_factory=list)  # seconds per call, one per timed repetition

    def repetition(self, warm: bool = True) -> float:
        if self.prepare is not None:
            self.prepare()
        if warm:  # a few untimed calls: the previous library evicted this one's lines from the caches
            self.run(self.position, max(1, self.iterations // 10))
            self.position += max(1, self.iterations // 10)
        start = time.perf_counter_ns()
        self.run(self.position, self.iterations)
        elapsed = (time.perf_counter_ns() - start) * 1e-9
        self.position += self.iterations
        return elapsed / self.iterations


def calibrate(cell: Cell, target_s: float) -> None:
    """Runs the cell until its first calls are out of the way, then picks the iterations of one repetition."""
    if cell.prepare is not None:
        cell.prepare()
    cell.run(0, 2)  # first calls: JIT compilation, lazy allocation
    n = 1
    while True:
        start = time.perf_counter()
        cell.run(cell.position, n)
        elapsed = time.perf_counter() - start
        cell.position += n
        if elapsed >= target_s / 8 or n >= 1 << 16:
            break
        n *= 4
    per_call = elapsed / n
    cell.iterations = max(1, min(1 << 18, round(target_s / per_call)))


def describe(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    q = statistics.quantiles(ordered, n=4, method="inclusive") if len(ordered) > 1 else [ordered[0]] * 3
    return {"median_s": statistics.median(ordered), "q1_s": q[0], "q3_s": q[2], "min_s": ordered[0]}


# ---------------------------------------------------------------------- memory


def _read_status() -> dict[str, int]:
    values = {}
    with open("/proc/self/status") as status:
        for line in status:
            key, _, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = int(rest.split()[0]) * 1024
    return values


def _memory_child(library: str, capacity: int, seed: int) -> None:
    """In a child process: the resident memory a full pendulum buffer adds; prints one JSON line."""
    cls = ADAPTERS[library]
    cls.load()
    obs_dim, act_dim = SHAPES["pendulum"]
    work = make_workload(obs_dim, act_dim, [], seed, fill_rows=min(FILL_CHUNK, capacity))
    # A small buffer first, used once and dropped, so that what any first use costs (numba's JIT,
    # torch's lazy set-up, allocator pools) is resident before the baseline and not counted.
    small = cls(64, obs_dim, act_dim, alpha=ALPHA, seed=seed)
    fill_buffer(small, 64, work, seed)
    small.update_token(small.token(small.sample(32, BETA)), np.ones(32, dtype=np.float32))
    del small
    gc.collect()
    before = _read_status()["VmRSS"]
    try:  # reset the peak to what is resident now (Linux >= 4.0)
        with open("/proc/self/clear_refs", "w") as clear:
            clear.write("5")
        peak_reset = True
    except OSError:
        peak_reset = False
    adapter = cls(capacity, obs_dim, act_dim, alpha=ALPHA, seed=seed)
    fill_buffer(adapter, capacity, work, seed)
    gc.collect()
    after = _read_status()
    print(
        json.dumps(
            {
                "library": library,
                "capacity": capacity,
                "rss_before": before,
                "rss_after": after["VmRSS"],
                "hwm_after": after["VmHWM"],
                "peak_reset": peak_reset,
            }
        )
    )


def start_memory_children(libraries: list[str], capacity: int, seed: int) -> dict[str, subprocess.Popen]:
    """Starts one child per library; they import and fill while this process loads its own libraries.

    RSS is per process, so running them side by side changes only their wall time; they are
    collected (collect_memory) before any timing starts, so they never compete with it."""
    return {
        name: subprocess.Popen(
            [
                sys.executable,
                str(Path(__file__).resolve()),
                "--memory-child",
                name,
                "--memory-capacity",
                str(capacity),
                "--seed",
                str(seed),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in libraries
    }


def collect_memory(procs: dict[str, subprocess.Popen], capacity: int) -> dict[str, Any]:
    obs_dim, act_dim = SHAPES["pendulum"]
    raw = capacity * (2 * obs_dim + act_dim + 2) * 4  # obs + act + reward + next_obs + terminated, float32
    results: dict[str, Any] = {}
    for name, proc in procs.items():
        try:
            out, err = proc.communicate(timeout=900)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            err = "timed out after 900 s\n" + err
        line = next((line for line in reversed(out.splitlines()) if line.startswith("{")), None)
        if proc.returncode != 0 or line is None:
            results[name] = {"error": (err.strip().splitlines() or ["no output"])[-1][:300]}
            continue
        data = json.loads(line)
        trees = ADAPTERS[name].tree_bytes(capacity)
        rss = data["rss_after"] - data["rss_before"]
        peak = data["hwm_after"] - data["rss_before"] if data["peak_reset"] else None
        results[name] = {
            "rss_delta_bytes": rss,
            "peak_delta_bytes": peak,
            "raw_bytes": raw,
            "tree_bytes": trees,
            "ratio_to_raw": rss / raw,
            "ratio_to_raw_plus_trees": rss / (raw + trees),
        }
    return results


def _available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as info:
            for line in info:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def estimated_bytes(library: str, capacity: int, obs_dim: int, act_dim: int) -> int:
    """A generous guess of a full buffer's size: rows with a quarter on top, plus the trees."""
    row = (2 * obs_dim + act_dim + 2) * 4 + 16
    return int(capacity * row * 1.25) + ADAPTERS[library].tree_bytes(capacity)


# ---------------------------------------------------------------------- the run


def load_libraries(names: list[str]) -> tuple[list[str], dict[str, str], dict[str, str]]:
    available, skipped, versions = [], {}, {}
    for name in names:
        cls = ADAPTERS[name]
        try:
            cls.load()
        except UnavailableError as error:
            skipped[name] = str(error)
            log(f"SKIPPED {name}: {error}")
            continue
        available.append(name)
        versions[name] = cls.version
        extra = f" ({cls.how_loaded})" if getattr(cls, "how_loaded", "") else ""
        log(f"loaded {name} {cls.version}{extra}")
    return available, skipped, versions


def _group(
    libraries: list[str], capacity: int, obs_dim: int, act_dim: int, budget: int | None
) -> list[list[str]]:
    """Splits the libraries into sets whose buffers fit in memory together (usually one set)."""
    if budget is None:
        return [libraries]
    groups: list[list[str]] = [[]]
    used = 0
    for name in libraries:
        need = estimated_bytes(name, capacity, obs_dim, act_dim)
        if groups[-1] and used + need > budget:
            groups.append([])
            used = 0
        groups[-1].append(name)
        used += need
    return groups


def run_group(
    names: list[str], shape: str, capacity: int, opts: Options, work: Workload
) -> tuple[list[dict], dict]:
    obs_dim, act_dim = SHAPES[shape]
    adapters: dict[str, Adapter] = {}
    setup: dict[str, float] = {}
    for name in names:
        start = time.perf_counter()
        try:
            adapter = ADAPTERS[name](capacity, obs_dim, act_dim, alpha=ALPHA, seed=opts.seed)
            fill_buffer(adapter, capacity, work, opts.seed)
        except Exception as error:  # e.g. out of memory: report it, go on with the others
            log(f"  {name}: could not build a full buffer ({type(error).__name__}: {error}); skipped here")
            continue
        adapters[name] = adapter
        setup[name] = time.perf_counter() - start
    cells: list[Cell] = []
    for op in opts.ops:
        for batch in opts.batches if op in ("sample", "update", "step") else [None]:
            for name, adapter in adapters.items():
                tokens: list[Any] = []
                prepare = None
                if op == "update":
                    # Batches sampled right before each repetition: the other operations overwrite slots
                    # meanwhile, and pe_ddpg would skip the updates of those as stale (less work).
                    def prepare(
                        adapter: Adapter = adapter, tokens: list[Any] = tokens, batch: int = batch
                    ) -> None:
                        tokens[:] = [adapter.token(adapter.sample(batch, BETA)) for _ in range(TOKEN_POOL)]

                cells.append(
                    Cell(name, op, batch, _op_runner(adapter, op, batch or 0, work, tokens), prepare)
                )
    for cell in cells:
        calibrate(cell, opts.target_s)
    # Round by round: every cell once per round, the libraries' order rotating, so
    # that drift (other tenants, frequency) lands on every library alike.
    by_op: dict[tuple[str, int | None], list[Cell]] = {}
    for cell in cells:
        by_op.setdefault((cell.op, cell.batch), []).append(cell)
    for round_ in range(opts.rounds + 1):  # round 0 warms up, untimed
        for series in by_op.values():
            k = round_ % len(series)
            for cell in series[k:] + series[:k]:
                t = cell.repetition()
                if round_ > 0:
                    cell.times.append(t)
    records = []
    for cell in cells:
        records.append(
            {
                "shape": shape,
                "obs_dim": obs_dim,
                "act_dim": act_dim,
                "capacity": capacity,
                "op": cell.op,
                "batch": cell.batch,
                "library": cell.library,
                "iterations_per_rep": cell.iterations,
                "reps_s": cell.times,
                **describe(cell.times),
            }
        )
    del adapters, cells, by_op
    gc.collect()
    return records, setup


def machine_info() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), cpu)
    except OSError:
        pass
    info: dict[str, Any] = {
        "host": platform.node(),
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load_average": os.getloadavg(),
    }
    mem = _available_memory()
    if mem:
        info["mem_available_gb"] = round(mem / 2**30, 1)
    torch = sys.modules.get("torch")
    if torch is not None:
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    try:
        root = HERE.parent
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        # --no-optional-locks: a read-only look that never rewrites the index of a shared tree.
        dirty = subprocess.run(
            ["git", "--no-optional-locks", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        info["git"] = commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return info


# ---------------------------------------------------------------------- report


def _us(seconds: float) -> str:
    us = seconds * 1e6
    if us >= 1000:
        return f"{us:,.0f}"
    if us >= 100:
        return f"{us:.0f}"
    if us >= 10:
        return f"{us:.1f}"
    return f"{us:.2f}"


def _op_label(op: str, batch: int | None) -> str:
    return {
        "add": "add(1)",
        "extend": f"extend({EXTEND_ROWS})",
        "sample": f"sample({batch})",
        "update": f"update_priorities({batch})",
        "step": f"step({batch})",
    }[op]


def _index(records: list[dict]) -> dict[tuple, dict]:
    return {(r["shape"], r["capacity"], r["op"], r["batch"], r["library"]): r for r in records}


def comparisons(records: list[dict], libraries: list[str]) -> list[dict]:
    """For each (shape, capacity, op, batch): pe_ddpg against the fastest peer."""
    index = _index(records)
    keys = sorted({(r["shape"], r["capacity"], r["op"], r["batch"] or 0) for r in records})
    out = []
    for shape, capacity, op, batch in keys:
        b = batch or None
        pe = index.get((shape, capacity, op, b, "pe_ddpg"))
        peers = [
            index[(shape, capacity, op, b, lib)]
            for lib in libraries
            if lib != "pe_ddpg" and lib not in VARIANTS and (shape, capacity, op, b, lib) in index
        ]
        if pe is None or not peers:
            continue
        fastest = min(peers, key=lambda r: r["median_s"])
        out.append(
            {
                "shape": shape,
                "capacity": capacity,
                "op": op,
                "batch": b,
                "pe_ddpg_s": pe["median_s"],
                "fastest_peer": fastest["library"],
                "fastest_peer_s": fastest["median_s"],
                "speedup": fastest["median_s"] / pe["median_s"],
                "slower_than": {
                    r["library"]: r["median_s"] / pe["median_s"]
                    for r in peers
                    if r["median_s"] < pe["median_s"]
                },
            }
        )
    return out


def bars(records: list[dict], memory: dict[str, Any], libraries: list[str]) -> list[dict]:
    """The bars of issue 4, checked on this run's numbers."""
    index = _index(records)
    out = []

    def speedup(op: str, batch: int | None, against: str | None, capacity: int = 1_000_000) -> tuple | None:
        pe = index.get(("pendulum", capacity, op, batch, "pe_ddpg"))
        if pe is None:
            return None
        if against:
            other = index.get(("pendulum", capacity, op, batch, against))
            peers = [other] if other else []
        else:
            peers = [
                index[k]
                for k in index
                if k[:4] == ("pendulum", capacity, op, batch) and k[4] != "pe_ddpg" and k[4] not in VARIANTS
            ]
        if not peers:
            return None
        best = min(peers, key=lambda r: r["median_s"])
        return best["median_s"] / pe["median_s"], best["library"], pe["median_s"], best["median_s"]

    checks = [
        ("training step, 1e6 pendulum, batch 256: >= 8x the fastest peer", "step", 256, None, 8.0),
        ("training step, 1e6 pendulum, batch 64: >= 5x the fastest peer", "step", 64, None, 5.0),
        ("sample(256), 1e6 pendulum: >= 10x cpprb", "sample", 256, "cpprb", 10.0),
        ("extend(1000), 1e6 pendulum: no slower than the fastest peer", "extend", None, None, 1.0),
        ("add(1), 1e6 pendulum: no slower than the fastest peer", "add", None, None, 1.0),
    ]
    for text, op, batch, against, goal in checks:
        got = speedup(op, batch, against)
        if got is None:
            out.append({"bar": text, "status": "not measured"})
            continue
        ratio, peer, pe_s, peer_s = got
        out.append(
            {
                "bar": text,
                "goal": goal,
                "measured": ratio,
                "peer": peer,
                "pe_ddpg_s": pe_s,
                "peer_s": peer_s,
                "status": "met" if ratio >= goal else "NOT met",
            }
        )
    pe_mem = memory.get("pe_ddpg", {})
    text = "memory of a full 1e6 pendulum buffer: <= 1.2x raw data + trees"
    if "ratio_to_raw_plus_trees" not in pe_mem:
        out.append({"bar": text, "status": "not measured"})
    else:
        ratio = pe_mem["ratio_to_raw_plus_trees"]
        status = "met" if ratio <= 1.2 else "NOT met"
        if pe_mem["raw_bytes"] != 1_000_000 * 36:
            status = f"measured at capacity {pe_mem['raw_bytes'] // 36:,}, not 1e6: not judged"
        out.append({"bar": text, "goal": 1.2, "measured": ratio, "status": status})
    return out


def markdown(result: dict[str, Any]) -> str:
    records, libraries = result["records"], result["libraries"]
    index = _index(records)
    lines = []
    info = result["machine"]
    lines.append(
        f"## Replay-buffer benchmark ({result['date']}, {info.get('cpu')}, {info.get('cpus')} CPUs, "
        f"git {info.get('git', '?')})"
    )
    lines.append("")
    lines.append(
        "Median time per call in µs; in brackets that time over pe_ddpg's (above 1: pe_ddpg is faster). "
        f"{result['options']['rounds']} rounds, alpha {ALPHA}, beta {BETA}, full buffers."
    )
    versions = ", ".join(f"{lib} {result['versions'][lib]}" for lib in libraries)
    lines.append(f"Libraries: {versions}.")
    variants = [lib for lib in libraries if lib in VARIANTS]
    if variants:
        lines.append(
            f"{', '.join(variants)}: pe_ddpg's own prioritization variants, not peers; their brackets are the "
            "ratio to proportional pe_ddpg (pe_ddpg_lap samples with beta = 0: LAP's learner uses no weights; "
            "pe_ddpg_uniform is the uniform buffer PAL samples from)."
        )
    for name, reason in result["skipped"].items():
        lines.append(f"Skipped {name}: {reason}.")
    for shape in result["options"]["shapes"]:
        obs_dim, act_dim = SHAPES[shape]
        for capacity in result["options"]["capacities"]:
            present = [
                lib for lib in libraries if any(k[:2] == (shape, capacity) and k[4] == lib for k in index)
            ]
            if not present:
                continue
            lines.append("")
            lines.append(f"### {shape} (obs {obs_dim}, act {act_dim}), capacity {capacity:,}")
            lines.append("")
            lines.append("| operation | " + " | ".join(present) + " |")
            lines.append("|---|" + "---:|" * len(present))
            seen = []
            for r in records:
                key = (r["op"], r["batch"])
                if r["shape"] == shape and r["capacity"] == capacity and key not in seen:
                    seen.append(key)
            for op, batch in seen:
                pe = index.get((shape, capacity, op, batch, "pe_ddpg"))
                cells = []
                for lib in present:
                    r = index.get((shape, capacity, op, batch, lib))
                    if r is None:
                        cells.append("\u2013")
                    elif lib == "pe_ddpg" or pe is None:
                        cells.append(f"**{_us(r['median_s'])}**" if lib == "pe_ddpg" else _us(r["median_s"]))
                    else:
                        cells.append(f"{_us(r['median_s'])} ({r['median_s'] / pe['median_s']:.1f}\u00d7)")
                lines.append(f"| {_op_label(op, batch)} | " + " | ".join(cells) + " |")
    if result["memory"]:
        cap = result["options"]["memory_capacity"]
        lines.append("")
        lines.append(f"### Memory of a full pendulum buffer, capacity {cap:,} (child process per library)")
        lines.append("")
        lines.append(
            "Raw data: obs + act + reward + next_obs + terminated as float32, 36 bytes a transition. "
            "Trees: the library's sum/min trees as its source lays them out (pe_ddpg: 4-ary, 16-byte "
            "nodes; its per-slot generation counters count as overhead, not trees)."
        )
        lines.append("")
        lines.append(
            "| library | RSS delta MB | peak delta MB | raw MB | trees MB | RSS / raw | RSS / (raw + trees) |"
        )
        lines.append("|---|---:|---:|---:|---:|---:|---:|")
        for lib, m in result["memory"].items():
            if "error" in m:
                lines.append(f"| {lib} | failed: {m['error']} | | | | | |")
                continue
            peak = f"{m['peak_delta_bytes'] / 1e6:.1f}" if m["peak_delta_bytes"] is not None else "?"
            lines.append(
                f"| {lib} | {m['rss_delta_bytes'] / 1e6:.1f} | {peak} | {m['raw_bytes'] / 1e6:.1f} | "
                f"{m['tree_bytes'] / 1e6:.1f} | {m['ratio_to_raw']:.2f} | "
                f"{m['ratio_to_raw_plus_trees']:.2f} |"
            )
    if result["bars"]:
        lines.append("")
        lines.append("### Bars (issue 4)")
        lines.append("")
        lines.append("| bar | measured | status |")
        lines.append("|---|---:|---|")
        for b in result["bars"]:
            if "measured" not in b:
                lines.append(f"| {b['bar']} | \u2013 | {b['status']} |")
            elif "peer" in b:
                lines.append(
                    f"| {b['bar']} | {b['measured']:.2f}\u00d7 vs {b['peer']} ({_us(b['pe_ddpg_s'])} µs vs "
                    f"{_us(b['peer_s'])} µs) | {b['status']} |"
                )
            else:
                lines.append(f"| {b['bar']} | {b['measured']:.2f}\u00d7 | {b['status']} |")
    slower = [c for c in result["comparisons"] if c["slower_than"]]
    lines.append("")
    lines.append("### Where pe_ddpg is slower than a peer")
    lines.append("")
    if not slower:
        lines.append("Nowhere in this run.")
    for c in slower:
        peers = ", ".join(f"{lib} {1 / ratio:.2f}\u00d7 faster" for lib, ratio in c["slower_than"].items())
        lines.append(
            f"- {c['shape']} {c['capacity']:,} {_op_label(c['op'], c['batch'])}: "
            f"pe_ddpg {_us(c['pe_ddpg_s'])} µs; {peers}"
        )
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib is missing: no plot")
        return False
    steps = [r for r in result["records"] if r["op"] == "step"]
    if not steps:
        return False
    shapes = [s for s in result["options"]["shapes"] if any(r["shape"] == s for r in steps)]
    batches = sorted({r["batch"] for r in steps})
    fig, axes = plt.subplots(
        len(shapes), len(batches), figsize=(4.2 * len(batches), 3.6 * len(shapes)), squeeze=False, sharex=True
    )
    styles = {
        "pe_ddpg": ("tab:red", "o"),
        "cpprb": ("tab:blue", "s"),
        "torchrl": ("tab:orange", "^"),
        "tianshou": ("tab:green", "v"),
        "numpy": ("tab:gray", "D"),
        "pe_ddpg_rank": ("tab:purple", "P"),
        "pe_ddpg_lap": ("tab:brown", "X"),
        "pe_ddpg_uniform": ("tab:olive", "*"),
    }
    for i, shape in enumerate(shapes):
        for j, batch in enumerate(batches):
            ax = axes[i][j]
            for lib in result["libraries"]:
                points = sorted(
                    (r["capacity"], r)
                    for r in steps
                    if r["shape"] == shape and r["batch"] == batch and r["library"] == lib
                )
                if not points:
                    continue
                x = [c for c, _ in points]
                y = [r["median_s"] * 1e6 for _, r in points]
                low = [max(0.0, (r["median_s"] - r["q1_s"]) * 1e6) for _, r in points]
                high = [max(0.0, (r["q3_s"] - r["median_s"]) * 1e6) for _, r in points]
                color, marker = styles.get(lib, (None, "x"))
                ax.errorbar(x, y, yerr=[low, high], label=lib, color=color, marker=marker, capsize=2, lw=1.5)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{shape}, batch {batch}", fontsize=10)
            ax.grid(True, which="both", alpha=0.3)
            if j == 0:
                ax.set_ylabel("µs per training step")
            if i == len(shapes) - 1:
                ax.set_xlabel("capacity")
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle("sample(B) → update_priorities(B) → add(1): median, IQR bars", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


# ---------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> dict[str, Any]:
    opts = parse_args(argv)
    started = time.perf_counter()
    children = {}
    if opts.memory:
        log(
            f"memory: a full pendulum buffer of {opts.memory_capacity:,} per library, each in a child process"
        )
        children = start_memory_children(opts.libraries, opts.memory_capacity, opts.seed)
    libraries, skipped, versions = load_libraries(opts.libraries)
    memory: dict[str, Any] = {}
    if children:
        for name in skipped:  # it failed to load here too: its child has nothing to say
            children[name].kill()
            children[name].communicate()
        memory = collect_memory({k: v for k, v in children.items() if k in libraries}, opts.memory_capacity)
    if not libraries:
        raise SystemExit("no library could be loaded")
    available = _available_memory()
    budget = (
        int(opts.max_memory_gb * 2**30)
        if opts.max_memory_gb
        else (int(available * 0.7) if available else None)
    )
    records: list[dict] = []
    setup_s: dict[str, dict[str, float]] = {}
    notes: list[str] = []
    for shape in opts.shapes:
        obs_dim, act_dim = SHAPES[shape]
        work = make_workload(obs_dim, act_dim, opts.batches, opts.seed)
        for capacity in opts.capacities:
            groups = _group(libraries, capacity, obs_dim, act_dim, budget)
            if len(groups) > 1:
                note = (
                    f"{shape} {capacity:,}: the buffers do not fit in memory together, so the libraries ran "
                    f"in {len(groups)} sets, each interleaved within itself: {groups}"
                )
                notes.append(note)
                log(note)
            for names in groups:
                group_start = time.perf_counter()
                log(f"{shape} capacity {capacity:,}: {', '.join(names)}")
                got, setup = run_group(names, shape, capacity, opts, work)
                records += got
                setup_s[f"{shape}/{capacity}"] = {**setup_s.get(f"{shape}/{capacity}", {}), **setup}
                log(
                    f"  done in {time.perf_counter() - group_start:.1f} s (fill: "
                    + ", ".join(f"{k} {v:.1f} s" for k, v in setup.items())
                    + ")"
                )
    result: dict[str, Any] = {
        "benchmark": "replay",
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine_info(),
        "options": {
            "quick": opts.quick,
            "libraries": opts.libraries,
            "shapes": opts.shapes,
            "capacities": opts.capacities,
            "batches": opts.batches,
            "ops": opts.ops,
            "rounds": opts.rounds,
            "target_ms": opts.target_s * 1e3,
            "memory_capacity": opts.memory_capacity,
            "seed": opts.seed,
            "name": opts.name,
            "alpha": ALPHA,
            "beta": BETA,
            "eps": replay_adapters.EPS,
            "extend_rows": EXTEND_ROWS,
        },
        "libraries": libraries,
        "versions": versions,
        "skipped": skipped,
        "notes": {name: ADAPTERS[name].notes for name in libraries},
        "run_notes": notes,
        "records": records,
        "memory": memory,
        "setup_s": setup_s,
    }
    result["comparisons"] = comparisons(records, libraries)
    result["bars"] = bars(records, memory, libraries)
    result["wall_s"] = time.perf_counter() - started
    table = markdown(result)
    print(table)
    opts.out.mkdir(parents=True, exist_ok=True)
    json_path = opts.out / f"{opts.name}.json"
    json_path.write_text(json.dumps(result, indent=1, default=float))
    png_path = opts.out / f"{opts.name}_step.png"
    drew = plot(result, png_path)
    log(f"wrote {json_path}" + (f" and {png_path}" if drew else "") + f" in {result['wall_s']:.0f} s")
    return result


if __name__ == "__main__":
    main()
