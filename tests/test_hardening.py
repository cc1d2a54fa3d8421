"""Issue 6's guarantees: no drift over 1e7 updates, and checkpoints that survive a crash; issue 35's: a damaged
checkpoint is skipped, whatever is damaged."""

from __future__ import annotations

import csv
import json
import math
import shutil
import sys
import textwrap
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from damage import DAMAGES, Damage, named, read_manifest, resign, rewrite_buffer_header, tree_hash, write_manifest
from pe_ddpg import CheckpointError, Config, PrioritizedReplayBuffer, load_agent, preset, train
from pe_ddpg.agent import Agent
from pe_ddpg.buffers import make_buffer
from pe_ddpg.checkpoint import (
    latest_checkpoint,
    newest_header,
    read_agent_state,
    read_checkpoint,
    read_newest_intact,
    write_checkpoint,
)
from pe_ddpg.envs import task_sizes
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


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run with checkpoints after episodes 2 and 4, made once: each test damages a copy."""
    out = tmp_path_factory.mktemp("trained") / "run"
    train(preset("thesis", **FAST), out=out, progress=False)
    return out


@pytest.fixture
def run(trained: Path, tmp_path: Path) -> Path:
    shutil.copytree(trained, tmp_path / "run")
    return tmp_path / "run"


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [record.getMessage() for record in caplog.records if record.name == "pe_ddpg"]


@pytest.mark.parametrize("case", DAMAGES, ids=str)
def test_a_damaged_checkpoint_is_refused_in_one_line_and_skipped_by_every_reader(
        run: Path, case: Damage, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(run.parent)  # where the crafted pickle would write the file it names
    newest, older = run / "checkpoints" / "episode-000004", run / "checkpoints" / "episode-000002"
    case.damage(newest)
    before = tree_hash(run)
    with pytest.raises(CheckpointError) as refused:
        read_checkpoint(newest, sizes=task_sizes)
    text = str(refused.value)
    assert text.startswith(f"{newest}: ") and case.message in text, text
    assert text.isprintable() and "weights_only" not in text and "Traceback" not in text
    # The resume's reader (the single-process loop's and the distributed driver's) falls back.
    found = read_newest_intact(run / "checkpoints", partial(read_checkpoint, sizes=task_sizes))
    assert found is not None and found.path == older and found.episodes_done == 2
    [warning] = _warnings(caplog)  # the same line as the refusal (but for the memory free, where that is said)
    assert warning.startswith(f"skipped checkpoint episode-000004: {case.message}")
    assert warning.endswith("; using episode-000002") and warning.isprintable()
    # So do evaluate's and export's (load_agent), and the study's look at the newest header where state.json is bad.
    caplog.clear()
    agent, _ = load_agent(run)
    assert agent.updates == read_agent_state(older if case.agent else newest)[1]["updates"]
    assert len(_warnings(caplog)) == (1 if case.agent else 0)
    header = newest_header(run / "checkpoints")  # state.json's fields, but not the RNG states, which it never reads
    assert header is not None and header.episodes_done == (2 if case.agent and "state.json" in case.message else 4)
    assert tree_hash(run) == before, "reading a damaged checkpoint must change nothing"
    assert not (run.parent / "pwned").exists()


@pytest.mark.parametrize("case", named("flipped bit in state.json", "agent.pt of other shapes",
                                       "buffer.bin of capacity 1e15"), ids=str)
def test_a_resume_past_a_damaged_checkpoint_redoes_its_episodes(run: Path, case: Damage,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    first_time = _rows(run)
    newest = run / "checkpoints" / "episode-000004"
    case.damage(newest)
    damaged = {path.name: path.read_bytes() for path in newest.iterdir()}
    resumed = train(preset("thesis", **FAST), out=run, progress=False, resume=True)
    [warning] = _warnings(caplog)
    assert warning.startswith("skipped checkpoint episode-000004: ") and case.message in warning
    assert len(resumed.returns) == 4 and _rows(run) == first_time
    assert read_checkpoint(newest).episodes_done == 4
    # Set aside while the run redid its episodes, and removed only when the new checkpoint took its place.
    assert not (run / "checkpoints" / "skipped-episode-000004").exists() and damaged != {
        path.name: path.read_bytes() for path in newest.iterdir()}


def test_a_checkpoint_refused_everywhere_is_refused_in_one_line_and_nothing_changes(run: Path) -> None:
    for path in (run / "checkpoints").iterdir():
        named("state.json nested 100,000 deep")[0].damage(path)
    before = tree_hash(run)
    with pytest.raises(CheckpointError, match=r"no intact checkpoint in .*: episode-000004: state\.json is not one "
                       r"pe_ddpg wrote \(nested too deeply\); episode-000002: "):
        train(preset("thesis", **FAST).replace(episodes=6), out=run, progress=False, resume=True)
    assert tree_hash(run) == before


def test_a_checkpoint_of_format_1_still_resumes_and_is_checked_but_for_its_own_checksum(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """tests/data/run-format1: a run of two episodes written by pe_ddpg before state.json had a checksum."""
    run = tmp_path / "run"
    shutil.copytree(Path(__file__).parent / "data" / "run-format1", run)
    old = run / "checkpoints" / "episode-000002"
    assert "sha256" not in read_manifest(old) and read_manifest(old)["format"] == 1
    assert read_checkpoint(old, sizes=task_sizes).episodes_done == 2
    config = Config.from_dict(json.loads((run / "config.json").read_text()))
    first_two = _rows(run)
    resumed = train(config.replace(episodes=3), out=run, progress=False, resume=True)
    assert len(resumed.returns) == 3 and _rows(run)[:2] == first_two and not _warnings(caplog)
    assert read_manifest(run / "checkpoints" / "episode-000003")["format"] == 2
    # Altered without its checksum to say so, a format-1 state.json is still checked field by field.
    manifest = read_manifest(old)
    (old / "state.json").write_text(json.dumps({**manifest, "total_steps": "forty"}))
    with pytest.raises(CheckpointError, match=r"state\.json is not one pe_ddpg wrote \(total_steps is 'forty', "
                       r"not a whole number >= 0\)"):
        read_checkpoint(old)


def test_a_new_checkpoint_has_a_checksum_that_covers_its_metadata(run: Path) -> None:
    newest = run / "checkpoints" / "episode-000004"
    manifest = read_manifest(newest)
    assert manifest["format"] == 2
    write_manifest(newest, manifest)  # recomputed the way docs/design/hardening.md describes: the same
    assert read_manifest(newest)["sha256"] == manifest["sha256"]
    for key, value in [("episodes_done", 3), ("total_steps", 1), ("counters", {"updates": 1})]:
        (newest / "state.json").write_text(json.dumps({**manifest, key: value}))
        with pytest.raises(CheckpointError, match=r"state\.json is corrupt \(it does not match its own checksum\)"):
            read_checkpoint(newest)


@pytest.mark.parametrize("case", named("flipped bit in state.json", "crafted pickle as agent.pt",
                                       "buffer.bin of capacity 1e15"), ids=str)
def test_a_distributed_checkpoint_with_a_damaged_file_is_skipped(tmp_path: Path, case: Damage,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    """The distributed driver's checkpoints (one buffer per shard, the actors' RNG states) read as it resumes them,
    without Ray: written here as its _save_checkpoint writes them."""
    config = preset("thesis", **FAST).replace(actors=2, shards=2, buffer_size=1001)
    agent = Agent.from_config(config, 3, 1)
    shards = [make_buffer(config, 3, 1, seed=k, capacity=capacity) for k, capacity in enumerate((501, 500))]
    actor = {"noise": {"rng": np.random.default_rng(1).bit_generator.state, "state": [0.5]},
             "random_actions": np.random.default_rng(2).bit_generator.state,
             "env": np.random.default_rng(3).bit_generator.state}
    for episodes in (2, 4):
        write_checkpoint(tmp_path, config=config, episodes_done=episodes, total_steps=100 * episodes,
                         agent_state=agent.state_dict(), buffer=shards, keep=2,
                         rng_states={"learner": np.random.default_rng(4).bit_generator.state,
                                     "actors": [actor, None]},
                         counters={"updates": 5, "samples": 7, "inserts": 9, "lost": 0})
    newest = tmp_path / "episode-000004"
    if case.name == "buffer.bin of capacity 1e15":  # shard 1's buffer, then
        rewrite_buffer_header(newest / "buffer-shard01.bin",
                              lambda header: json.dumps({**header, "arguments": {
                                  **header["arguments"], "capacity": 10**15}}).encode())
        resign(newest)
        message = case.message.replace("buffer.bin", "buffer-shard01.bin")
    else:
        case.damage(newest)
        message = case.message
    before = tree_hash(tmp_path)
    found = read_newest_intact(tmp_path, partial(read_checkpoint, sizes=task_sizes))
    assert found is not None and found.episodes_done == 2 and len(found.buffers) == 2
    assert found.rng_states["actors"][1] is None and found.counters["inserts"] == 9
    [warning] = _warnings(caplog)
    assert warning.startswith("skipped checkpoint episode-000004: ") and message in warning
    assert tree_hash(tmp_path) == before
