"""Issue 6's guarantees: no drift over 1e7 updates, and checkpoints that survive a crash."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from pe_ddpg import CheckpointError, PrioritizedReplayBuffer, preset, train
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint
from processes import child_process


def test_ten_million_updates_do_not_drift_and_never_sample_a_zero() -> None:
    capacity = 100_003  # neither a power of two nor of four
    buffer = PrioritizedReplayBuffer(capacity, 1, 1, alpha=1.0, eps=0.0, seed=7)
    zeros = np.zeros((capacity, 1), np.float32)
    buffer.extend(zeros, zeros, zeros[:, 0], zeros, zeros[:, 0])
    rng = np.random.default_rng(11)
    calls, per_call = 1000, 10_000
    for call in range(calls):
        indices = rng.integers(0, capacity, per_call)
        # |delta| log-uniform over 1e-8 .. 1e8, a tenth exactly zero (never sampled: eps = 0).
        priorities = 10.0 ** rng.uniform(-8, 8, per_call) * (rng.random(per_call) > 0.1)
        buffer.update_priorities(indices, priorities * rng.choice([-1.0, 1.0], per_call))
        if call % 50 == 49:
            stored = buffer.priorities()
            exact = math.fsum(stored)
            assert abs(buffer.total_priority - exact) <= 1e-12 * exact
            batch = buffer.sample(4096, beta=0.5)
            assert np.all(stored[batch.indices] > 0.0)
            assert np.all((batch.weights > 0.0) & (batch.weights <= 1.0))


FAST = {"episodes": 4, "max_episode_steps": 50, "hidden_sizes": (16, 16), "checkpoint_every": 2,
        "learning_starts": 10}

# Writes the second checkpoint's buffer halfway, signals, and hangs there until killed.
_CRASHING_RUN = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import pe_ddpg.buffers as buffers
    from pe_ddpg import preset, train

    out, marker, settings = sys.argv[1], Path(sys.argv[2]), eval(sys.argv[3])
    original, saves = buffers._Persistence.save, []

    def save_then_hang(self, path):
        saves.append(path)
        if len(saves) == 2:
            Path(path).write_bytes(b"PEDDPGRB" + bytes(1000))  # the start of a buffer file
            marker.write_text(str(path))
            time.sleep(300)
        return original(self, path)

    buffers._Persistence.save = save_then_hang
    train(preset("thesis", **settings), out=out, progress=False)
""")


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(handle)]


@pytest.mark.slow
def test_a_run_killed_while_writing_a_checkpoint_resumes_from_the_previous_one(tmp_path: Path) -> None:
    run, marker = tmp_path / "run", tmp_path / "writing"
    with child_process([sys.executable, "-c", _CRASHING_RUN, str(run), str(marker), repr(FAST)]) as child:
        deadline = time.monotonic() + 120
        while not marker.exists():
            assert child.poll() is None, "the run ended before reaching its second checkpoint"
            assert time.monotonic() < deadline, "the run never reached its second checkpoint"
            time.sleep(0.05)
        child.kill()
        child.wait()

    # The half-written checkpoint is not one; the first is intact.
    newest = latest_checkpoint(run / "checkpoints")
    assert newest is not None and newest.name == "episode-000002"
    assert read_checkpoint(newest).episodes_done == 2
    assert any(p.name.startswith(".partial-") for p in (run / "checkpoints").iterdir())

    config = preset("thesis", **FAST)
    resumed = train(config, out=run, progress=False, resume=True)
    assert len(resumed.returns) == 4
    assert not any(p.name.startswith(".partial-") for p in (run / "checkpoints").iterdir())
    train(config, out=tmp_path / "uninterrupted", progress=False)
    assert _rows(run) == _rows(tmp_path / "uninterrupted")


@pytest.mark.parametrize("name", ["agent.pt", "buffer.bin"])
def test_a_truncated_checkpoint_file_is_refused(tmp_path: Path, name: str) -> None:
    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False)
    checkpoints = sorted((tmp_path / "run" / "checkpoints").iterdir())
    assert [path.name for path in checkpoints] == ["episode-000002", "episode-000004"]
    for checkpoint in checkpoints:
        data = (checkpoint / name).read_bytes()
        (checkpoint / name).write_bytes(data[: len(data) // 2])
        with pytest.raises(CheckpointError, match=f"{name} is truncated or corrupt"):
            read_checkpoint(checkpoint)
    before = _rows(tmp_path / "run")
    with pytest.raises(CheckpointError, match=r"no intact checkpoint in .*episode-000004: .*; episode-000002: "):
        train(config.replace(episodes=6), out=tmp_path / "run", progress=False, resume=True)
    assert _rows(tmp_path / "run") == before, "a refused resume must change nothing"


@pytest.mark.parametrize("name", ["agent.pt", "buffer.bin", "state.json"])
def test_resume_falls_back_to_the_newest_intact_checkpoint(tmp_path: Path, name: str,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    config = preset("thesis", **FAST)
    train(config, out=tmp_path / "run", progress=False)
    newest = latest_checkpoint(tmp_path / "run" / "checkpoints")
    assert newest is not None and newest.name == "episode-000004"
    first_time = _rows(tmp_path / "run")
    data = (newest / name).read_bytes()
    (newest / name).write_bytes(data[:-10] if name != "state.json" else b"{")
    resumed = train(config, out=tmp_path / "run", progress=False, resume=True)
    [warning] = [record.getMessage() for record in caplog.records if record.name == "pe_ddpg"]
    assert warning.startswith("skipped checkpoint episode-000004: ") and warning.endswith("; using episode-000002")
    # Episodes 3 and 4 were done again from the older checkpoint, exactly as the first time.
    assert len(resumed.returns) == 4 and _rows(tmp_path / "run") == first_time
    assert read_checkpoint(tmp_path / "run" / "checkpoints" / "episode-000004").episodes_done == 4


class _RunsCode:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, ("touch pwned",))


def test_loading_a_checkpoint_never_runs_code_from_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    train(preset("thesis", **FAST), out=tmp_path / "run", progress=False)
    checkpoint = latest_checkpoint(tmp_path / "run" / "checkpoints")
    assert checkpoint is not None
    torch.save({"agent": _RunsCode(), "torch_rng": torch.get_rng_state()}, checkpoint / "agent.pt")
    # Make the manifest agree with the planted file, so only the loader stands in the way.
    manifest = json.loads((checkpoint / "state.json").read_text())
    data = (checkpoint / "agent.pt").read_bytes()
    manifest["files"]["agent.pt"] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (checkpoint / "state.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="cannot be read"):
        read_checkpoint(checkpoint)
    assert not (tmp_path / "pwned").exists()
