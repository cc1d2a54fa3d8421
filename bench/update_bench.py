"""What each change to the update's Python buys, paired in one process (issue 37).

Agents of the thesis preset's shapes (Pendulum-v1's sizes, 400-300 networks, batch 64), one per contender, all
made from the same seed, update from the same prioritized batches in turn, in balanced orders
(training_bench.round_orders). The contenders are the plain update of tests/reference_update.py, a second
copy of it (the control: its ratio is the benchmark's noise), the plain update with each of the package's
changes switched on alone, and Agent.update, which has all of them. ``--compile`` adds torch.compile of the
plain update. Every contender's parameters are compared bit for bit with the plain update's at the end.

    python bench/update_bench.py [--updates 2000] [--warmup 200] [--compile]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from reference_update import ReferenceUpdate  # noqa: E402
from training_bench import paired_ratio, round_orders  # noqa: E402

SWITCHES = {"fused Adam on cached lists": {"fused_adam": True},
            "one-step discounts": {"one_step_discounts": True},
            "no .to(cpu)": {"no_copy_on_cpu": True}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=2000, help="paired rounds timed")
    parser.add_argument("--warmup", type=int, default=200, help="paired rounds before the timed ones")
    parser.add_argument("--compile", action="store_true", help="add torch.compile of the plain update")
    options = parser.parse_args()
    torch.set_num_threads(1)
    from pe_ddpg import Agent, preset
    from pe_ddpg.buffers import make_buffer

    config = preset("thesis", algo="pe-ddpg")
    rng = np.random.default_rng(0)
    buffer = make_buffer(config, 3, 1, seed=1)
    for _ in range(config.buffer_size):
        buffer.add(rng.standard_normal(3, dtype=np.float32), rng.uniform(-1, 1, 1).astype(np.float32),
                   float(rng.standard_normal()), rng.standard_normal(3, dtype=np.float32), False)
    batches = []
    for _ in range(256):
        batch = buffer.sample(config.batch_size, beta=0.4)
        buffer.update_priorities(batch.indices, rng.standard_normal(config.batch_size).astype(np.float32),
                                 generations=batch.generations)
        batches.append(batch)

    def agent() -> Agent:
        torch.manual_seed(0)
        return Agent.from_config(config, 3, 1)

    agents: dict[str, Agent] = {}
    updates: dict[str, Callable[[Any], Any]] = {}
    for name, switches in {"plain": {}, "plain (control)": {}, **SWITCHES}.items():
        agents[name] = agent()
        updates[name] = ReferenceUpdate(agents[name], **switches)
    agents["Agent.update"] = agent()
    updates["Agent.update"] = agents["Agent.update"].update
    if options.compile:
        # The plain update: dynamo cannot trace Agent.update's direct kernel call (functionalization refuses the
        # in-place fused Adam on parameters it did not make), while it knows torch.optim.Adam.step.
        agents["torch.compile(plain)"] = agent()
        updates["torch.compile(plain)"] = torch.compile(ReferenceUpdate(agents["torch.compile(plain)"]))
    names = list(updates)
    orders = round_orders(len(names), 0)
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for round_ in range(options.warmup + options.updates):
        batch = batches[round_ % len(batches)]
        for index in next(orders):
            name = names[index]
            begun = time.perf_counter()
            updates[name](batch)
            if round_ >= options.warmup:
                seconds[name].append(time.perf_counter() - begun)

    plain = agents["plain"].state_dict()
    print(f"Update only, paired in one process: thesis preset's networks, batch 64, {options.updates} rounds after "
          f"{options.warmup}, balanced orders; 1 torch thread, torch {torch.__version__}, "
          f"{platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d')}\n")
    print("| contender | us per update (median) | ratio to plain, median of blocks | quartiles of blocks | "
          "saved (us, median) | bitwise equal to plain |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in names:
        ratio = paired_ratio(seconds, name, "plain")
        state = agents[name].state_dict()
        equal = all(torch.equal(value, plain[network][key]) for network in ("actor", "critic", "critic_target")
                    for key, value in state[network].items())
        saved = np.median(np.array(seconds["plain"]) - np.array(seconds[name]))
        print(f"| {name} | {1e6 * np.median(seconds[name]):.0f} | {ratio['block_median']:.4f} | "
              f"{ratio['block_q1']:.4f}-{ratio['block_q3']:.4f} | {1e6 * saved:.0f} | {equal} |")


if __name__ == "__main__":
    main()
