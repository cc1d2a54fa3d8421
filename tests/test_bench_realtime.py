"""bench/realtime_bench.py runs end to end on a tiny budget and writes its JSON, table and figure (what it measures
is the benchmark's, not asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pe_ddpg.scheduling import SchedulingError, require_realtime_priority

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import machine  # noqa: E402  (bench/machine.py: what a benchmark ran on)


def test_host_steal_is_a_share_of_the_blocks_processor_time_or_nothing_where_it_cannot_be_read(
        monkeypatch: pytest.MonkeyPatch) -> None:
    ticks = iter([(100, 10_000), (130, 11_000)])
    monkeypatch.setattr(machine, "_cpu_ticks", lambda: next(ticks))
    with machine.host_steal() as steal:
        assert steal == []  # filled on leaving the block
    assert steal == [3.0]  # 30 of the 1,000 ticks that passed
    monkeypatch.setattr(machine, "_cpu_ticks", lambda: None)  # not Linux, or /proc/stat unreadable
    with machine.host_steal() as steal:
        pass
    assert steal == []
    monkeypatch.undo()
    if Path("/proc/stat").exists():
        with machine.host_steal() as steal:
            sum(range(200_000))
        assert len(steal) <= 1 and all(0.0 <= share <= 100.0 for share in steal)


@pytest.mark.slow
def test_the_realtime_bench_runs_every_part_and_resumes_the_comparison(tmp_path: Path) -> None:
    command = [sys.executable, str(ROOT / "bench" / "realtime_bench.py"), "--quick", "--parts", "bars,jitter,compare",
               "--rates", "100",
               "--batches", "64,256", "--out", str(tmp_path)]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    bars = json.loads((tmp_path / "realtime_bars.json").read_text())
    assert set(bars["median"]) >= {"p99_error_ms", "late_per_1000", "updates_per_second",
                                   "alone_updates_per_second", "updates_ratio"}
    assert bars["median"]["alone_updates_per_second"] > 0
    if Path("/proc/stat").exists():
        assert 0.0 <= bars["rounds"][0]["host_steal_percent"] <= 100.0
    jitter = json.loads((tmp_path / "realtime_jitter.json").read_text())
    assert [r["case"] for r in jitter["rounds"]] == ["plant alone", "beside the learner"]
    for case in jitter["rounds"]:
        assert case["steps"] > 100 and case["p99_wait_late_ms"] >= 0.0
        # The whole error includes the wait's lateness; what Python adds after the wait is never below zero.
        assert case["p99_gil_ms"] >= 0.0 and case["p99_error_ms"] >= 0.0
    compare = json.loads((tmp_path / "realtime_compare.json").read_text())
    assert sorted(compare["runs"]) == [f"100hz_batch{batch}_{mode}_seed00" for batch in (256, 64)
                                       for mode in ("async", "sequential")]
    assert all(len(run["returns"]) == compare["episodes"] for run in compare["runs"].values())
    table = (tmp_path / "realtime.md").read_text()
    assert "## 1. The bars" in table and "## 2. Where the timing error comes from" in table
    assert "## 3. Sequential against asynchronous" in table
    assert table.strip() in proc.stdout and (tmp_path / "realtime_compare.png").stat().st_size > 1000
    # Finished runs are kept: the comparison again does no run (and says none).
    stamps = {path: path.stat().st_mtime_ns for path in (tmp_path / "compare").glob("*/episodes.csv")}
    again = subprocess.run([*command, "--parts", "compare"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "compare: 100hz" not in again.stderr
    assert {path: path.stat().st_mtime_ns for path in stamps} == stamps


def may_take_realtime_priority() -> bool:
    try:
        require_realtime_priority(20)
    except SchedulingError:  # not Linux, or not permitted
        return False
    return True


@pytest.mark.slow
@pytest.mark.skipif(not may_take_realtime_priority(),
                    reason="the shared and spikes parts run the control loop under SCHED_FIFO, which this process "
                           "may not take (CI, as root, may)")
def test_the_realtime_bench_runs_its_parts_beside_a_busy_process(tmp_path: Path) -> None:
    command = [sys.executable, str(ROOT / "bench" / "realtime_bench.py"), "--quick", "--parts", "shared,spikes",
               "--out", str(tmp_path)]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    shared = json.loads((tmp_path / "realtime_shared.json").read_text())
    (round_,) = shared["rounds"]
    assert round_["alone"]["updates_per_second"] > 0
    # Each loop ran under the scheduling it was meant to, as its episodes.csv read it back from the kernel.
    assert [round_[loop]["rt_priority"] for loop in ("normal", "real-time", "real-time, learner too")] == [0, 20, 20]
    assert all(len(round_[loop]["loadavg_before"]) == 3 for loop in ("normal", "real-time"))
    spikes = json.loads((tmp_path / "realtime_spikes.json").read_text())
    assert [r["case"] for r in spikes["rounds"]] == [
        "collector as Python's", "collector between episodes",
        "collector between episodes, learner at real-time priority"]
    for r in spikes["rounds"]:
        assert r["steps"] > 50 and all(spike["error_ms"] > spikes["spike_ms"] for spike in r["spikes"])
    # Python's own collector ran during the steps or not; pe_ddpg's never does.
    assert all(r["collections_in_cycle"] == 0 for r in spikes["rounds"][1:])
    table = (tmp_path / "realtime.md").read_text()
    assert "## 4. Beside a busy process" in table and "## 5. Where a long period comes from" in table
