"""The distributed benchmark (bench/distributed_bench.py): its Ray hops part runs on a tiny budget and writes its
JSON and table; the summary reads every part's JSON (the others made up here) into one page with the bars and
the figure. No timing is asserted."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from pe_ddpg import Config

# The slow tier (python -m pytest -m slow): a benchmark's script run end to end.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "distributed_bench.py"


def test_the_hops_part_runs_and_the_summary_reads_every_part(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--parts", "hops", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    hops = json.loads((tmp_path / "distributed_hops.json").read_text())["median_us"]
    assert {"push chunk of 1, per transition", "sample(256) from 4 shards, per batch",
            "in-process add(1), per transition"} <= set(hops)
    assert all(value > 0 for value in hops.values())

    spec = importlib.util.spec_from_file_location("distributed_bench", SCRIPT)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    machine = "test"
    (tmp_path / "distributed_collection.json").write_text(json.dumps({
        "machine": machine, "steps_per_second": {"1": 100.0, "8": 700.0}, "efficiency": {"1": 1.0, "8": 0.875}}))
    fed = bench.learner_case(1, Config().learner_prefetch)  # the bar's case
    (tmp_path / "distributed_learner.json").write_text(json.dumps({
        "machine": machine, "rounds": 1, "median": {"single-process loop": 100.0, fed: 85.0},
        "ratio": {"single-process loop": 1.0, fed: 0.85}}))
    run = {"seed": 0, "seconds": [0.0, 1.0], "steps": [200, 400], "returns": [-1200.0, -800.0],
           "run_seconds": [2.0], "updates": [10.0]}
    (tmp_path / "distributed_learning.json").write_text(json.dumps({
        "machine": machine, "episodes": 2, "seeds": 1, "curves": {"single process": [run], "2 actors": [run]}}))
    page = bench.summarize(tmp_path)
    assert "| 8 | 700 | 0.88 | met |" in page
    assert f"| {fed} | 85.0 | 0.85 |" in page and "NOT met" in page
    assert "| 2 actors | -1000 (-1000) | 2 | 10 |" in page
    assert (tmp_path / "distributed_learning.png").stat().st_size > 0
