"""The training-loop benchmark (bench/training_bench.py) runs on a tiny budget and writes its table and JSON.

Stable-Baselines3 is only in the bench's requirements: where it is missing it must be skipped with a
printed reason, and pe_ddpg's runs still measured. No timing is asserted: what is checked is that every
contender was measured, that the parts add up, that the ratios are those of the recorded steps, and that the
orders of the paired rounds are balanced.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "training_bench.py"
sys.path.insert(0, str(ROOT / "bench"))
from training_bench import Floor, balanced_orders, round_orders  # noqa: E402

HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None


def test_paired_benchmark_times_every_contender_and_its_parts(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--pairs", "20", "--pair-warmup", "70", "--rounds", "0",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    paired = json.loads((tmp_path / "training.json").read_text())["paired"]
    expected = {"pe_ddpg DDPG", "pe_ddpg DDPG (control)", "pe_ddpg PE-DDPG", "pe_ddpg DDPG, 8-8 networks", "floor"}
    if HAS_SB3:
        expected.add("Stable-Baselines3 DDPG")
    else:
        assert "Stable-Baselines3 is not installed: skipped" in proc.stderr
    assert set(paired["per_step"]) == expected
    for name, parts in paired["per_step"].items():
        assert len(paired["step_seconds"][name]) == 20
        assert math.isclose(parts["step"], sum(paired["step_seconds"][name]) / 20)
        assert parts["update"] > 0 and parts["update"] <= parts["step"] * (1 + 1e-9)
        inner = sum(seconds for part, seconds in parts.items() if part.startswith("update: "))
        assert inner <= parts["update"] * (1 + 1e-9), name
        if name.startswith("pe_ddpg"):
            assert all(parts[part] > 0 for part in ("act", "noise", "env", "buffer", "update: batch to tensors",
                                                   "update: target and critic forward", "update: backward",
                                                   "update: optimizers", "update: target update"))
            assert math.isclose(parts["step"], sum(parts[part] for part in ("act", "noise", "env", "buffer",
                                                                           "update", "loop")), rel_tol=1e-6)
    control = paired["ratios"]["pe_ddpg DDPG (control) / pe_ddpg DDPG"]
    steps = paired["step_seconds"]
    assert math.isclose(control["ratio"], np.median(steps["pe_ddpg DDPG (control)"]) / np.median(steps["pe_ddpg DDPG"]))
    assert control["blocks"] == 5 and control["block_q1"] <= control["block_median"] <= control["block_q3"]
    table = (tmp_path / "training.md").read_text()
    assert "| **step** |" in table and "pe_ddpg PE-DDPG / pe_ddpg DDPG" in table and "step / floor" in table
    assert table.strip() in proc.stdout


@pytest.mark.parametrize("n", range(2, 8))
def test_paired_orders_give_every_contender_each_place_and_each_predecessor_alike(n: int) -> None:
    orders = balanced_orders(n)
    assert all(sorted(order) == list(range(n)) for order in orders)
    for place in range(n):
        assert sorted(order[place] for order in orders) == sorted(list(range(n)) * (len(orders) // n))
    follows = [(order[i], order[i + 1]) for order in orders for i in range(n - 1)]
    counts = {pair: follows.count(pair) for pair in follows}
    assert len(counts) == n * (n - 1) and len(set(counts.values())) == 1


def test_round_orders_keep_each_square_balanced_and_vary_who_starts_after_whom() -> None:
    n, squares = 6, 200
    orders = round_orders(n, seed=3)
    rounds = [next(orders) for _ in range(n * squares)]
    for start in range(0, len(rounds), n):  # each square: every contender once in every place
        square = rounds[start:start + n]
        assert all(sorted(order[place] for order in square) == list(range(n)) for place in range(n))
    # Across rounds, the first of one after the last of the one before: in one fixed square that is always the
    # same contender; here every contender follows every other there, and none much more often than the rest.
    boundaries = [(before[-1], after[0]) for before, after in itertools.pairwise(rounds)]
    for contender in range(n):
        predecessors = [last for last, first in boundaries if first == contender]
        counts = [predecessors.count(other) for other in range(n)]
        assert min(counts) > 0.5 * len(predecessors) / n and max(counts) < 1.5 * len(predecessors) / n


def test_the_floor_is_the_updates_27_matrix_products() -> None:
    """Forward passes: target actor, target critic, critic, actor, critic (3 layers each); backward: the critic's
    weights and inputs (5), the actor loss through the critic's last two layers to the action (2), the actor (5)."""
    floor = Floor()
    assert len(floor.products) == 27
    flops = sum(2 * operands[-1].numel() * (operands[1].shape[1] if len(operands) == 4 else operands[0].shape[1])
                for operands in floor.products)
    # Forward: 5 passes of about 64 * (3*400 + 400*300 + 300) multiply-adds; backward about twice that, less.
    assert 0.9 * 5 * 2 * 64 * 121_500 * 2 < flops < 5 * 2 * 64 * 121_500 * 3


@pytest.mark.slow  # the slow tier: a benchmark's script run end to end
def test_training_bench_measures_both_algorithms(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--steps", "200", "--warmup", "200", "--rounds", "1",
                           "--pairs", "10", "--pair-warmup", "0", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "training.json").read_text())["separate"]
    expected = {"pe_ddpg DDPG", "pe_ddpg PE-DDPG"}
    if HAS_SB3:
        expected.add("Stable-Baselines3 DDPG")
    else:
        assert "Stable-Baselines3 is not installed: skipped" in proc.stderr
    assert set(result["median"]) == expected
    for seconds in result["median"].values():
        assert math.isfinite(seconds) and seconds > 0
    ratio = result["ratios"]["PE-DDPG / DDPG time per step"]
    assert math.isclose(ratio, result["median"]["pe_ddpg PE-DDPG"] / result["median"]["pe_ddpg DDPG"])
    table = (tmp_path / "training.md").read_text()
    assert "| pe_ddpg PE-DDPG |" in table and "PE-DDPG / DDPG time per step" in table
    assert table.strip() in proc.stdout
