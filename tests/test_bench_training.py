"""The training-loop benchmark (bench/training_bench.py) runs on a tiny budget and writes its table and JSON.

Stable-Baselines3 is only in the bench's requirements: where it is missing it must be skipped with a
printed reason, and pe_ddpg's two runs still measured. No timing is asserted.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "training_bench.py"


@pytest.mark.slow  # the slow tier: a benchmark's script run end to end
def test_training_bench_measures_both_algorithms(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--steps", "200", "--warmup", "200", "--rounds", "1",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "training.json").read_text())
    expected = {"pe_ddpg DDPG", "pe_ddpg PE-DDPG"}
    has_sb3 = importlib.util.find_spec("stable_baselines3") is not None
    if has_sb3:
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
