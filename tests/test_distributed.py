"""Ape-X on Ray, on a local cluster of this machine's CPUs (loopback only): the cross-shard distribution, a
run that learns, faults (actors and shards killed), resume with every transition back.

One cluster serves the whole module (pe_ddpg.train uses a Ray connection it finds); the Ctrl-C test, which
needs its own driver process, is in test_distributed_cli.py.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from damage import resign, rewrite_buffer_header
from pe_ddpg import PrioritizedReplayBuffer, load_buffer, preset, train
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint
from pe_ddpg.config import Config
from pe_ddpg.distributed import import_ray

try:
    ray = import_ray()  # with the loopback settings, before anything else imports Ray
except ValueError:
    pytest.skip("Ray is not installed (pip install 'pe-ddpg[ray]')", allow_module_level=True)

from pe_ddpg.distributed.learner import ShardedReplay, split_positions
from pe_ddpg.distributed.shard import Chunk, ReplayShard
from processes import descendants
from ray.exceptions import RayActorError
from test_buffer_distribution import grouped_chisquare

# Small networks, short episodes, the replay ratio held (ratio_tolerance): seconds per run.
FAST: dict[str, Any] = {"hidden_sizes": (32, 32), "max_episode_steps": 50, "batch_size": 32, "learning_starts": 100,
                        "random_steps": 100, "actors": 2, "shards": 2, "chunk_size": 25, "ratio_tolerance": 100.0,
                        "remote_timeout": 45.0, "checkpoint_every": 2}


@pytest.fixture(scope="module", autouse=True)
def cluster() -> Iterator[None]:
    # The workers inherit this process's environment: with this folder on their path they make toy_envs' tasks.
    tests = str(Path(__file__).parent)
    path = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = tests if not path else f"{tests}{os.pathsep}{path}"
    # "local": a cluster of its own; ray.init() would join the newest one on this machine, another test's.
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
             configure_logging=False)
    yield
    ray.shutdown()
    if path is None:
        del os.environ["PYTHONPATH"]
    else:
        os.environ["PYTHONPATH"] = path


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


def workers(kind: str) -> list[int]:
    """This test process's Ray workers running a ``kind`` actor (RolloutActor, ReplayShard), past its __init__.

    A worker's command line is its Ray process title: ray::<name>:<class>.__init__ while the actor starts, then
    ray::<class> or ray::<class>.<method>.
    """
    return [pid for pid, command in descendants(os.getpid()).items()
            if command.startswith(f"ray::{kind}")]


# ---------------------------------------------------------------- exact prioritization over shards

def _filled_shards(config: Config, sizes: list[int], rng: np.random.Generator) -> tuple[list[Any], Any]:
    """Shards holding sizes[k] transitions each, and one buffer holding all of them, with the same priorities.

    Transition j has obs[0] = j, so where a sampled row came from is known; priorities span six decades.
    """
    shard_class = ray.remote(ReplayShard)
    handles = [shard_class.remote(k, config, 3, 1, k) for k in range(len(sizes))]  # kept until the replay starts them
    single = PrioritizedReplayBuffer(sum(sizes), 3, 1, alpha=config.alpha, eps=config.priority_eps, seed=0) \
        if config.prioritized else None
    first = 0
    for handle, size in zip(handles, sizes, strict=True):
        ids = np.arange(first, first + size, dtype=np.float32)
        obs = np.stack([ids, rng.standard_normal(size), rng.standard_normal(size)], axis=1).astype(np.float32)
        fields = (obs, rng.uniform(-1, 1, (size, 1)).astype(np.float32), rng.standard_normal(size).astype(np.float32),
                  obs + 1, np.zeros(size, np.float32), rng.integers(1, 4, size).astype(np.float32))
        td = 10.0 ** rng.uniform(-3, 3, size) if config.prioritized else None
        ray.get(handle.insert.remote(Chunk(*fields, td_errors=td)), timeout=60)
        if single is not None:
            single.update_priorities(single.extend(*fields), td)
        first += size
    return handles, single


@pytest.mark.slow
def test_a_batch_over_shards_is_the_batch_of_one_buffer_holding_them_all() -> None:
    config = preset("default", actors=1, shards=3, buffer_size=3000)
    sizes = [1000, 250, 700]  # unequal, so the shards' totals differ
    handles, single = _filled_shards(config, sizes, np.random.default_rng(1))
    replay = ShardedReplay(handles, batch_size=256, prioritized=True, rng=np.random.default_rng(2), timeout=60,
                           saved_shard=lambda k: None)
    replay.start([None, None, None])
    twin = np.random.default_rng(2)  # draws the same stratified targets as the replay's own generator
    counts = np.zeros(sum(sizes))
    for draw in range(300):
        request = replay.request()
        assert request is not None
        total = sum(replay.status[k].total for k in range(3))  # type: ignore[union-attr]
        batches = replay.collect(request, beta=0.4 + 0.002 * draw)
        assert batches is not None and len(batches) == 1
        batch = batches[0]
        assert len(batch) == 256
        ids = batch.obs[:, 0].astype(np.int64)
        counts += np.bincount(ids, minlength=len(counts))
        targets = (np.arange(256) + twin.random(256)) * (total / 256)
        if draw < 20:
            # The same targets in one buffer of all the shards' transitions: the same rows, the same weights.
            positions = np.minimum(targets / single.total_priority, 0.999999999)
            reference = single.sample_at(positions, beta=0.4 + 0.002 * draw)
            assert np.array_equal(reference.obs[:, 0].astype(np.int64), ids)
            for name in ("obs", "act", "reward", "next_obs", "terminated", "steps"):
                assert np.array_equal(getattr(batch, name), getattr(reference, name)), name
            np.testing.assert_allclose(batch.weights, reference.weights, rtol=2e-7)
            assert batch.weights.max() <= 1.0
    probabilities = single.priorities() / single.total_priority
    assert grouped_chisquare(counts, probabilities) > 1e-4
    # Each shard's own prioritization (RLlib's Ape-X: each batch from one shard) would be another distribution.
    per_shard = np.concatenate([p / p.sum() / 3 for p in np.split(single.priorities(), np.cumsum(sizes)[:-1])])
    assert grouped_chisquare(counts, per_shard) < 1e-10
    for handle in handles:
        ray.kill(handle)


@pytest.mark.slow
def test_uniform_shards_sample_every_transition_alike() -> None:
    config = preset("default", algo="ddpg", actors=1, shards=2, buffer_size=2000)
    handles, _ = _filled_shards(config, [600, 150], np.random.default_rng(3))
    replay = ShardedReplay(handles, batch_size=128, prioritized=False, rng=np.random.default_rng(4), timeout=60,
                           saved_shard=lambda k: None)
    replay.start([None, None])
    counts = np.zeros(750)
    for _ in range(200):
        request = replay.request()
        assert request is not None
        batches = replay.collect(request, beta=0.4)
        assert batches is not None and len(batches) == 1 and np.all(batches[0].weights == 1.0)
        counts += np.bincount(batches[0].obs[:, 0].astype(np.int64), minlength=750)
    assert grouped_chisquare(counts, np.full(750, 1 / 750)) > 1e-4
    for handle in handles:
        ray.kill(handle)


def test_split_positions_lays_the_shards_end_to_end() -> None:
    # Shard 0 holds [0, 2), shard 1 nothing, shard 2 [2, 8); a target at the total (rounding) stays in shard 2.
    parts = split_positions([2.0, 0.0, 6.0], np.array([0.0, 1.0, 1.999, 2.0, 5.0, 8.0]))
    np.testing.assert_allclose(parts[0], [0.0, 0.5, 0.9995])
    assert len(parts[1]) == 0
    np.testing.assert_allclose(parts[2], [0.0, 0.5, 1.0])
    assert parts[2][-1] < 1.0


# ---------------------------------------------------------------- runs

def test_a_prefetching_learner_keeps_up_with_actors_held_closer_than_its_prefetch(tmp_path: Path) -> None:
    # 8 batches of 32 at 0.25 samples per insert need a lead of 896 transitions, the tolerance allows 100: the
    # learner draws what fits (this run spun without an update or an episode when it waited for all 8).
    # It evaluates too, on the driver: after the episodes that pass each 200 steps, and at the end (500 steps).
    config = preset("default", **{**FAST, "episodes": 10, "samples_per_insert": 0.25, "learner_prefetch": 8,
                                  "eval_every": 200, "eval_episodes": 2})
    result = train(config, out=tmp_path / "run", progress=False)
    assert len(result.episodes) == 10 and result.metrics["updates"] > 0
    # A batch may start while the samples are at or below the ratio's limit, so it may end one batch above it.
    beyond = result.metrics["inserts"] - FAST["learning_starts"]
    assert result.metrics["samples_per_insert"] <= 0.25 + FAST["batch_size"] / beyond
    with (tmp_path / "run" / "evaluations.csv").open() as handle:
        evaluations = list(csv.DictReader(handle))
    steps = [int(row["total_steps"]) for row in evaluations]
    assert len(steps) == 3 and steps == sorted(steps) and steps[-1] == result.episodes[-1]["total_steps"]
    assert [step // 200 for step in steps[:2]] == [1, 2] and int(evaluations[-1]["episode"]) == 10


@pytest.mark.slow
def test_two_actors_and_two_shards_learn_and_write_episodes_and_checkpoints(tmp_path: Path) -> None:
    # Target: a random policy scores about -17 an episode, mu(s) = s scores 0; 40 episodes (1000 steps) learn it.
    config = preset("default", **{**FAST, "env_id": "toy_envs:PeDdpgTest/Target-v0", "episodes": 40,
                                  "max_episode_steps": None, "checkpoint_every": 10})
    result = train(config, out=tmp_path / "run", progress=False)
    table = rows(tmp_path / "run")
    assert len(table) == 40 and [int(r["episode"]) for r in table] == list(range(1, 41))
    assert list(table[0])[-3:] == ["actor", "updates", "samples_per_insert"]
    assert {int(r["actor"]) for r in table} == {0, 1}
    updates = [int(r["updates"]) for r in table]
    assert updates == sorted(updates) and updates[-1] > 500
    # Held near the single-process loop's ratio (32 samples per insert) by a ratio_tolerance of 100 transitions.
    assert 32.0 * (1 - 100 / 900) <= result.metrics["samples_per_insert"] <= 32.0
    returns = [float(r["return"]) for r in table]
    assert np.mean(returns[:5]) < -5 and np.mean(returns[-5:]) > -2.5, returns
    checkpoints = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert checkpoints == ["episode-000030", "episode-000040"]
    checkpoint = read_checkpoint(tmp_path / "run" / "checkpoints" / "episode-000040")
    assert len(checkpoint.buffers) == 2 and all(len(buffer) > 0 for buffer in checkpoint.buffers)
    assert sum(len(buffer) for buffer in checkpoint.buffers) == checkpoint.counters["inserts"] >= 1000
    assert checkpoint.counters["updates"] >= updates[-1]


# The kill tests wait for what they test, not for a number of episodes: how soon Ray has a killed actor back
# depends on the machine's load. Once it has shown, the callback stops the run as Ctrl-C does (which writes a
# checkpoint); the episode budget is only a cap, and a run that reaches it has failed the test.
_CAP = 200


@pytest.mark.slow
def test_a_killed_actor_is_restarted_and_the_run_goes_on(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    killed: dict[str, float] = {}
    actors_after: set[int] = set()

    def kill_both_ways(record: dict[str, float]) -> None:
        pids = workers("RolloutActor")
        if "sigkill" not in killed and len(pids) == 2:  # both actors are up
            os.kill(pids[0], signal.SIGKILL)
            killed["sigkill"], killed["pid"] = record["episode"], pids[0]
        elif "sigkill" in killed and "ray.kill" not in killed and record["episode"] >= killed["sigkill"] + 4:
            name = next(n for n in ray.util.list_named_actors() if n.endswith("/actor1"))
            ray.kill(ray.get_actor(name), no_restart=False)
            killed["ray.kill"] = record["episode"]
        elif "ray.kill" in killed and record["episode"] > killed["ray.kill"] + 1:
            actors_after.add(int(record["actor"]))
            if actors_after == {0, 1}:
                raise KeyboardInterrupt

    with caplog.at_level(logging.WARNING, logger="pe_ddpg"), pytest.raises(KeyboardInterrupt):
        train(preset("default", **FAST, episodes=_CAP), out=tmp_path / "run", progress=False,
              on_episode=kill_both_ways)
    table = rows(tmp_path / "run")
    assert "ray.kill" in killed and len(table) < _CAP, killed
    assert killed["pid"] not in workers("RolloutActor")
    # A kill shows as a failed call only where a call was in flight (else Ray's restart is all there is), and
    # the retries while Ray restarts the actor are not reported again: at most one report per call a kill can
    # fail (two are queued at an actor; Ray may run the second on the restarted actor before another fails).
    failures = [m for m in caplog.messages if m.startswith("actor ") and "Ray restarts it" in m]
    assert len(failures) <= 2 * 2, caplog.messages
    # Both actors finished episodes after the second kill.
    assert {int(r["actor"]) for r in table[int(killed["ray.kill"]) + 1:]} == {0, 1}
    assert int(table[-1]["updates"]) > int(table[int(killed["ray.kill"]) - 1]["updates"])


@pytest.mark.slow
def test_a_killed_shard_is_reported_and_comes_back_from_the_last_checkpoint(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    seen: dict[str, int] = {}

    def kill_shard(record: dict[str, float]) -> None:
        if record["episode"] == 5:  # after the checkpoint of episode 4
            pids = workers("ReplayShard")
            assert len(pids) == 2
            os.kill(pids[0], signal.SIGKILL)
            seen["updates_at_kill"] = int(record["updates"])
        elif "back_at" not in seen and any(" is back, with " in m for m in caplog.messages):
            seen["back_at"] = int(record["episode"])
        elif "back_at" in seen and record["episode"] >= seen["back_at"] + 2:  # the shard has taken new transitions
            raise KeyboardInterrupt

    with caplog.at_level(logging.WARNING, logger="pe_ddpg"), pytest.raises(KeyboardInterrupt):
        train(preset("default", **{**FAST, "checkpoint_every": 4}, episodes=_CAP, keep_checkpoints=_CAP),
              out=tmp_path / "run", progress=False, on_episode=kill_shard)
    messages = caplog.messages
    down = [m for m in messages if " is down (" in m]
    assert len(down) == 1 and "sampling from the other shards until it is back" in down[0], messages
    shard = int(down[0].split()[2])
    saved = read_checkpoint(tmp_path / "run" / "checkpoints" / "episode-000004")
    later = messages[messages.index(down[0]) + 1:]
    # While the shard was down, later checkpoints kept its part of episode 4's: it comes back with that.
    assert f"replay shard {shard} was restarted; it comes back with its {len(saved.buffers[shard])} transitions " \
           "of the last checkpoint" in later, messages
    assert any(m.startswith(f"replay shard {shard} is back, with ") for m in later), messages
    table = rows(tmp_path / "run")
    assert len(table) < _CAP and int(table[-1]["updates"]) > seen["updates_at_kill"]
    # The shard holds its transitions of the checkpoint of episode 4 again, and more since.
    final = read_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))  # type: ignore[arg-type]
    assert final.episodes_done == len(table)
    before = {row.tobytes() for row in saved.buffers[shard]._export_state()["rows"][:, :-2]}
    after = {row.tobytes() for row in final.buffers[shard]._export_state()["rows"][:, :-2]}
    assert before < after
    # What the shard had taken since that checkpoint is counted lost, as the run said, and every other
    # transition inserted is in the final checkpoint (nothing overwritten: the buffers are far from full).
    back = next(m for m in later if m.startswith(f"replay shard {shard} is back, with "))
    lost = int(back.split("; the ")[1].split()[0])
    assert final.counters["lost"] == lost
    assert final.counters["inserts"] == sum(len(buffer) for buffer in final.buffers) + lost


@pytest.mark.slow
def test_a_shard_killed_at_the_end_is_waited_for_and_the_books_balance(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    def kill_shard(record: dict[str, float]) -> None:
        if record["episode"] == 6:  # the last: the run ends before it could notice
            os.kill(workers("ReplayShard")[0], signal.SIGKILL)

    with caplog.at_level(logging.WARNING, logger="pe_ddpg"):
        result = train(preset("default", **FAST, episodes=6), out=tmp_path / "run", progress=False,
                       on_episode=kill_shard)
    back = [m for m in caplog.messages if " is back, with " in m]
    assert len(back) == 1 and not any("could not be accounted for" in m for m in caplog.messages), caplog.messages
    metrics = result.metrics
    assert metrics["inserts"] == metrics["stored"] + metrics["overwritten"] + metrics["lost"] > 0
    lost = int(back[0].split("; the ")[1].split()[0])
    assert metrics["lost"] == lost and metrics["overwritten"] == 0
    # The last checkpoint holds the restored shard itself, not a copy of the one before: it balances too.
    final = read_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))  # type: ignore[arg-type]
    assert final.episodes_done == 6 and final.counters["lost"] == lost
    assert final.counters["inserts"] == sum(len(buffer) for buffer in final.buffers) + lost


@pytest.mark.slow
def test_actors_store_n_step_transitions(tmp_path: Path) -> None:
    # Count: state t, reward t + 1, truncated at 10 steps; each stored row can be checked on its own.
    config = preset("default", **{**FAST, "env_id": "toy_envs:PeDdpgTest/Count-v0", "max_episode_steps": None,
                                  "episodes": 12, "n_step": 3, "gamma": 0.5, "chunk_size": 7})
    train(config, out=tmp_path / "run", progress=False)
    checkpoint = read_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))  # type: ignore[arg-type]
    states = [buffer._export_state() for buffer in checkpoint.buffers]
    stored = np.concatenate([np.column_stack([state["rows"], state["steps"]]) for state in states])
    assert len(stored) >= 100
    for obs, _, reward, next_obs, terminated, steps in stored:
        k = min(3, 10 - int(obs))
        assert (steps, next_obs, terminated) == (k, obs + k, 0.0)
        assert reward == sum(0.5 ** i * (obs + i + 1) for i in range(k))
    # Every step of a finished episode is stored once; episodes the actors were in when the run ended have stored
    # their first steps only.
    counts = np.bincount(stored[:, 0].astype(int), minlength=10)
    assert np.all(np.diff(counts) <= 0) and counts[-1] >= 12, counts


@pytest.mark.slow
def test_an_environment_that_raises_ends_the_run_with_its_error(tmp_path: Path) -> None:
    # Retrying would raise again: the run stops, as a single-process run does, and leaves no actor or shard.
    config = preset("default", **{**FAST, "env_id": "toy_envs:PeDdpgTest/Broken-v0", "episodes": 10})
    with pytest.raises(RuntimeError, match="the plant's sensor failed"):
        train(config, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # it failed before its first episode
    deadline = time.monotonic() + 30
    while ray.util.list_named_actors() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.util.list_named_actors() == []


@pytest.mark.slow
def test_an_environment_that_cannot_be_made_on_the_actors_ends_the_run_at_its_start(tmp_path: Path) -> None:
    config = preset("default", **{**FAST, "env_id": "toy_envs:PeDdpgTest/Unmakeable-v0", "episodes": 10})
    with pytest.raises(RayActorError, match="no plant on this node"):
        train(config, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    deadline = time.monotonic() + 30
    while ray.util.list_named_actors() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.util.list_named_actors() == []


@pytest.mark.slow
def test_resume_brings_back_every_stored_transition(tmp_path: Path) -> None:
    config = preset("default", **FAST, episodes=10)
    train(config, out=tmp_path / "run", progress=False, stop_after=4)
    first = read_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))  # type: ignore[arg-type]
    assert first.path.name == "episode-000004"
    before = [{row.tobytes() for row in buffer._export_state()["rows"][:, :-2]} for buffer in first.buffers]
    # The driver waits for its inserts before a checkpoint: the shards hold exactly what the counters say.
    assert sum(len(rows_) for rows_ in before) == first.counters["inserts"] > 0
    assert first.counters["lost"] == 0 and [first.counters[f"shard{k}_added"] for k in range(2)] == \
        [len(rows_) for rows_ in before]
    result = train(config, out=tmp_path / "run", progress=False, resume=True)
    assert len(result.episodes) == 10 and result.metrics["inserts"] > first.counters["inserts"]
    final = read_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))  # type: ignore[arg-type]
    after = [{row.tobytes() for row in buffer._export_state()["rows"][:, :-2]} for buffer in final.buffers]
    for shard_before, shard_after in zip(before, after, strict=True):
        assert shard_before <= shard_after  # nothing lost: the buffers are far from full
    # The ledger goes on from the checkpoint's: every transition inserted in both parts is stored.
    assert result.metrics["inserts"] == result.metrics["stored"] == sum(map(len, after))
    assert result.metrics["overwritten"] == result.metrics["lost"] == 0
    assert final.counters["updates"] > first.counters["updates"]
    assert [int(r["episode"]) for r in rows(tmp_path / "run")] == list(range(1, 11))
    assert len(load_buffer(final.path / "buffer-shard00.bin")) == len(final.buffers[0])


@pytest.mark.slow
def test_a_resume_past_a_damaged_checkpoint_goes_on_from_the_one_before(tmp_path: Path,
                                                                        caplog: pytest.LogCaptureFixture) -> None:
    config = preset("default", **FAST, episodes=6)
    train(config, out=tmp_path / "run", progress=False, stop_after=4)
    newest = tmp_path / "run" / "checkpoints" / "episode-000004"
    older = read_checkpoint(tmp_path / "run" / "checkpoints" / "episode-000002")
    rewrite_buffer_header(newest / "buffer-shard01.bin", lambda header: json.dumps(
        {**header, "arguments": {**header["arguments"], "capacity": 10**15}}).encode())
    resign(newest)
    result = train(config, out=tmp_path / "run", progress=False, resume=True)
    [warning] = [record.getMessage() for record in caplog.records if record.name == "pe_ddpg"
                 and record.getMessage().startswith("skipped checkpoint")]
    assert warning.startswith("skipped checkpoint episode-000004: buffer-shard01.bin: describes a buffer too large "
                              "for memory") and warning.endswith("; using episode-000002")
    # Episodes 3 and 4 were done again from episode 2's checkpoint, and the books still balance.
    assert [int(r["episode"]) for r in rows(tmp_path / "run")] == list(range(1, 7))
    assert result.metrics["inserts"] > older.counters["inserts"]
    assert result.metrics["inserts"] == result.metrics["stored"] + result.metrics["overwritten"] + \
        result.metrics["lost"]
    assert read_checkpoint(tmp_path / "run" / "checkpoints" / "episode-000006").episodes_done == 6


# ---------------------------------------------------------------- joining a cluster

@pytest.mark.slow
def test_train_and_reproduce_join_a_running_cluster_by_its_address(tmp_path: Path) -> None:
    address = ray.get_runtime_context().gcs_address  # this module's cluster, on 127.0.0.1
    assert address.startswith("127.0.0.1:")
    common = ["--set", "max_episode_steps=20", "--set", "hidden_sizes=8,8", "--set", "learning_starts=10",
              "--set", "batch_size=8", "--quiet"]
    train_run = subprocess.run(
        [sys.executable, "-m", "pe_ddpg", "train", "--actors", "2", "--ray-address", address, "--episodes", "4",
         "--set", "chunk_size=10", "--out", str(tmp_path / "run"), *common],
        capture_output=True, text=True, check=False, timeout=300)
    assert train_run.returncode == 0 and "4 episodes" in train_run.stdout, train_run.stderr
    study = ["reproduce", "--out", str(tmp_path / "study"), "--seeds", "1", "--ray-address", address, *common]
    first = subprocess.run([sys.executable, "-m", "pe_ddpg", *study, "--episodes", "2"], capture_output=True,
                           text=True, check=False, timeout=300)
    assert first.returncode == 0, first.stderr
    assert sorted(p.name for p in (tmp_path / "study" / "runs").iterdir()) == ["ddpg-seed00", "pe-ddpg-seed00"]
    # Resumable as ever: two more episodes continue both runs from their checkpoints.
    again = subprocess.run([sys.executable, "-m", "pe_ddpg", *study, "--episodes", "4"], capture_output=True,
                           text=True, check=False, timeout=300)
    assert again.returncode == 0, again.stderr
    for run in (tmp_path / "study" / "runs").iterdir():
        assert [int(r["episode"]) for r in rows(run)] == [1, 2, 3, 4]
    assert (tmp_path / "study" / "tables.md").stat().st_size > 0
    # (study --ray-address, on the three-node cluster: test_distributed_cluster.py)
    # The runs and actors of those drivers are gone; this module's cluster serves on.
    assert ray.util.list_named_actors() == []
