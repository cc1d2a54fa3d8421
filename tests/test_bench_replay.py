"""The replay benchmark runs (bench/replay_bench.py --quick on a tiny size) and writes sane output.

Only the libraries this environment has take part (pe_ddpg and the numpy sum tree
at least); the others must be skipped with a reason. No timing is asserted: the
benchmark is where speed is judged, this only checks that it runs.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "replay_bench.py"
OPS = {"add", "extend", "sample", "update", "step"}

# The slow tier (python -m pytest -m slow): a benchmark's script run end to end.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], dict, Path]:
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--quick",
            "--capacities",
            "300",
            "--batches",
            "16",
            "--rounds",
            "2",
            "--target-ms",
            "0.5",
            "--memory-capacity",
            "2000",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        # Where TorchRL is installed but its C++ part not yet built for this torch, skip it rather
        # than spend a minute compiling inside the test suite.
        env={**os.environ, "PE_DDPG_BENCH_NO_BUILD": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc, json.loads((out / "replay.json").read_text()), out


def test_table_on_stdout(run: tuple) -> None:
    proc, result, _ = run
    table = proc.stdout
    assert "### pendulum (obs 3, act 1), capacity 300" in table
    for label in ("add(1)", "extend(1000)", "sample(16)", "update_priorities(16)", "step(16)"):
        assert f"| {label} |" in table
    header = next(line for line in table.splitlines() if line.startswith("| operation |"))
    assert header.split("|")[2].strip() == "pe_ddpg"
    assert "### Memory of a full pendulum buffer" in table
    assert "### Bars (issue 4)" in table
    # Every library that is not here is named, with its reason, in the table and in the log.
    for name, reason in result["skipped"].items():
        assert f"Skipped {name}: {reason}" in table
        assert f"SKIPPED {name}" in proc.stderr


def test_json_fields(run: tuple) -> None:
    _, result, _ = run
    assert {"pe_ddpg", "numpy"} <= set(result["libraries"])
    assert set(result["libraries"]) | set(result["skipped"]) == {
        "pe_ddpg",
        "cpprb",
        "torchrl",
        "tianshou",
        "numpy",
    }
    assert result["machine"]["cpus"] >= 1
    records = result["records"]
    seen = {(r["library"], r["op"], r["batch"]) for r in records}
    for library in result["libraries"]:
        for op in OPS:
            assert (library, op, 16 if op in ("sample", "update", "step") else None) in seen
    for r in records:
        assert r["shape"] == "pendulum"
        assert r["capacity"] == 300
        assert len(r["reps_s"]) == 2
        assert all(t > 0 and math.isfinite(t) for t in r["reps_s"])
        assert r["q1_s"] <= r["median_s"] <= r["q3_s"]
        assert r["iterations_per_rep"] >= 1
    for c in result["comparisons"]:
        assert c["speedup"] > 0
        assert c["fastest_peer"] != "pe_ddpg"
    assert len(result["bars"]) == 6


def test_memory_measured_in_children(run: tuple) -> None:
    _, result, _ = run
    for library in result["libraries"]:
        m = result["memory"][library]
        assert "error" not in m, m
        assert m["raw_bytes"] == 2000 * 36
        assert m["tree_bytes"] > 0
        assert m["rss_delta_bytes"] >= 0  # a tiny buffer may fit in pages the process already had
        assert m["ratio_to_raw_plus_trees"] == pytest.approx(
            m["rss_delta_bytes"] / (m["raw_bytes"] + m["tree_bytes"])
        )


def test_plot_written(run: tuple) -> None:
    _, _, out = run
    png = out / "replay_step.png"
    assert png.exists()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_variant_rows_are_not_peers(tmp_path: Path) -> None:
    """pe_ddpg_rank, pe_ddpg_lap and pe_ddpg_uniform: rows beside pe_ddpg under --name, in no comparison with the
    peers."""
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--libraries",
         "pe_ddpg,pe_ddpg_rank,pe_ddpg_lap,pe_ddpg_uniform,numpy",
         "--capacities", "300", "--batches", "16", "--rounds", "2", "--target-ms", "0.5", "--no-memory",
         "--out", str(tmp_path), "--name", "variants"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (tmp_path / "replay.json").exists()
    result = json.loads((tmp_path / "variants.json").read_text())
    assert result["libraries"] == ["pe_ddpg", "numpy", "pe_ddpg_rank", "pe_ddpg_lap", "pe_ddpg_uniform"]
    seen = {(r["library"], r["op"]) for r in result["records"]}
    assert {(lib, op) for lib in result["libraries"] for op in OPS} <= seen
    assert {c["fastest_peer"] for c in result["comparisons"]} == {"numpy"}
    assert all(set(c["slower_than"]) <= {"numpy"} for c in result["comparisons"])
    header = next(line for line in proc.stdout.splitlines() if line.startswith("| operation |"))
    assert [cell.strip() for cell in header.split("|")[2:7]] == ["pe_ddpg", "numpy", "pe_ddpg_rank", "pe_ddpg_lap",
                                                                 "pe_ddpg_uniform"]
    assert "pe_ddpg's own prioritization variants" in proc.stdout
