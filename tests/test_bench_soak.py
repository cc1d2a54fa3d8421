"""The soak (bench/soak.py) for 2 minutes instead of 30: faults of every kind on the 3-node local cluster (a process
killed every 20 s, a worker node lost every 45 s), and the run finishes with every transition accounted for and no
process of the cluster left. Learning and memory growth are the 30-minute soak's figures (bench/results/soak.md),
not asserted on this budget."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from processes import child_process

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def test_a_two_minute_soak_survives_every_fault_and_accounts_for_every_transition(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    command = [sys.executable, str(ROOT / "bench" / "soak.py"), "--minutes", "2", "--kill-every", "20",
               "--node-every", "45", "--node-down", "10", "--warmup-minutes", "1", "--sample-every", "6",
               "--out", str(tmp_path)]
    with child_process(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path) as child:
        out, err = child.communicate(timeout=480)
    assert child.returncode == 0, err[-3000:]
    result = json.loads((tmp_path / "soak.json").read_text())
    assert result["minutes"] >= 2.0
    faults = [(fault["fault"], fault.get("target")) for fault in result["faults"]]
    assert ("kill", "RolloutActor") in faults and ("kill", "ReplayShard") in faults, faults
    assert [kind for kind, _ in faults].count("node removed") == 2 == [kind for kind, _ in faults].count("node added")
    metrics = result["metrics"]
    assert metrics["inserts"] > 0 and metrics["inserts"] == metrics["stored"] + metrics["overwritten"] + metrics["lost"]
    assert metrics["calls_rollout_failed"] >= 1  # the killed actors' calls, counted
    assert result["processes_left"] == 0 and result["processes_seen"] >= 3 * 2 + 6  # raylets, GCS, workers
    assert len(result["samples"]) >= 15 and {"driver", "actors", "shards", "object_store"} <= set(result["samples"][0])
    assert all(sample["driver"] > 0 for sample in result["samples"])
    assert ": balanced;" in (tmp_path / "soak.md").read_text() and "| driver |" in out
    assert (tmp_path / "soak.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
