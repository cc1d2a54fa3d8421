"""Ape-X on a Ray cluster of three nodes on this machine (pe_ddpg.distributed.local_cluster: a head and two
workers, 2 CPUs each, loopback only): where actors and shards land, a node lost mid-run and one added back, and a
driver killed with SIGKILL. The slow tier: the cluster takes about 15 s to start, a run a minute."""

from __future__ import annotations

import collections
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pe_ddpg import preset, train
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint
from pe_ddpg.distributed.local_cluster import LocalCluster  # sets Ray's loopback settings before Ray is imported
from pe_ddpg.errors import RunError
from pe_ddpg.study import RunSpec, is_finished, run_study
from processes import child_process, descendants
from test_distributed import FAST, rows  # skips this module too where Ray is missing

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray")

# Four actors and two shards fill the three nodes' six CPUs, one each to be placed.
SPREAD: dict[str, Any] = {**FAST, "actors": 4, "shards": 2, "checkpoint_every": 4}


# The SIGTERM handler in force once the module's cluster had started, and the one set before it.
SIGTERM_AFTER_START: dict[str, Any] = {}


@pytest.fixture(scope="module")
def cluster() -> Iterator[LocalCluster]:
    tests = str(Path(__file__).parent)  # the workers make toy_envs' tasks
    path = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = tests if not path else f"{tests}{os.pathsep}{path}"
    def callers_handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, callers_handler)
    try:
        with LocalCluster(nodes=3, cpus_per_node=2) as made:
            SIGTERM_AFTER_START["handler"], SIGTERM_AFTER_START["callers"] = signal.getsignal(signal.SIGTERM), \
                callers_handler
            signal.signal(signal.SIGTERM, previous)
            yield made
    finally:
        signal.signal(signal.SIGTERM, previous)
    if path is None:
        del os.environ["PYTHONPATH"]
    else:
        os.environ["PYTHONPATH"] = path


def placement() -> dict[str, str]:
    """Every named actor of the running run (actor<i>, shard<k>) -> the node it runs on."""
    names = ray.util.list_named_actors()
    refs = {name.rpartition("/")[2]: ray.get_actor(name).node_id.remote() for name in names}
    return dict(zip(refs, ray.get(list(refs.values()), timeout=60), strict=True))


def test_the_cluster_keeps_the_callers_sigterm_handler(cluster: LocalCluster) -> None:
    # Ray's head node, started in this process, would otherwise leave its own, which exits without a checkpoint.
    assert SIGTERM_AFTER_START["handler"] is SIGTERM_AFTER_START["callers"]


def test_runs_spread_over_the_nodes_survive_a_lost_node_and_use_one_added_back(
        cluster: LocalCluster, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    nodes = [cluster.head.node_id] + [node.node_id for node in cluster.workers]
    seen: dict[str, Any] = {}

    def lose_a_node(record: dict[str, float]) -> bool:
        episode = int(record["episode"])
        if "placed" not in seen:
            seen["placed"] = placement()
        if episode == 6 and "removed" not in seen:  # after the checkpoint of episode 4
            # The worker node with a shard on it, so that a shard and its actors are lost together.
            shard_nodes = {seen["placed"][f"shard{k}"] for k in range(2)}
            node = next(node for node in cluster.workers if node.node_id in shard_nodes)
            seen["removed"] = node.node_id
            seen["moved"] = sorted(name for name, where in seen["placed"].items() if where == node.node_id)
            cluster.remove_node(node)
            seen["removed_at"] = episode
        elif "removed" in seen and "back" not in seen and any(" is back, with " in m for m in caplog.messages):
            seen["back"], seen["actors_after"] = episode, set()
        elif "back" in seen:
            seen["actors_after"].add(int(record["actor"]))
            if seen["actors_after"] == {0, 1, 2, 3}:  # every actor, the lost node's included, runs again
                seen["after"] = placement()
                return False  # the run ends here, with its checkpoint
        return None if episode < 300 else False

    with caplog.at_level(logging.WARNING, logger="pe_ddpg"):
        result = train(preset("default", **SPREAD, episodes=300), out=tmp_path / "run", progress=False,
                       on_episode=lose_a_node)
    # Spread: each node holds two of the six, the shards on two nodes (Ray's default packs the head first).
    assert sorted(collections.Counter(seen["placed"].values()).values()) == [2, 2, 2], seen
    assert set(seen["placed"].values()) == set(nodes) and seen["placed"]["shard0"] != seen["placed"]["shard1"]
    assert "after" in seen and len(result.episodes) < 300, seen
    # What ran on the lost node runs on the two others now.
    assert seen["removed"] not in seen["after"].values() and set(seen["after"]) == set(seen["placed"])
    shard = next(int(name[-1]) for name in seen["moved"] if name.startswith("shard"))
    messages = caplog.messages
    back = next(m for m in messages if m.startswith(f"replay shard {shard} is back, with "))
    lost = int(back.split("; the ")[1].split()[0])
    assert back.endswith(f"the {lost} it had taken since that checkpoint are lost"), back
    # The run's ledger: every transition inserted is stored, overwritten or counted lost, and the loss is the
    # one the run reported.
    metrics = result.metrics
    assert metrics["lost"] == lost and metrics["inserts"] == metrics["stored"] + metrics["overwritten"] + lost
    # The lost shard's calls, counted (sampled, probed, asked its status or sent a chunk).
    assert sum(count for key, count in metrics.items() if key.startswith("calls_") and "rollout" not in key) >= 1
    final = read_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))  # type: ignore[arg-type]
    assert sum(len(buffer) for buffer in final.buffers) == metrics["stored"]
    assert final.counters["lost"] == lost

    # A node added back: the next run's placements use it.
    added = cluster.add_node()
    seen.clear()
    train(preset("default", **SPREAD, episodes=2), out=tmp_path / "again", progress=False,
          on_episode=lambda record: seen.setdefault("placed", placement()) and None)
    assert added.node_id in seen["placed"].values()
    assert sorted(collections.Counter(seen["placed"].values()).values()) == [2, 2, 2], seen


def test_a_killed_driver_leaves_no_actor_on_the_cluster_and_resume_has_every_transition(
        cluster: LocalCluster, tmp_path: Path) -> None:
    run = tmp_path / "run"
    options = ["--ray-address", cluster.address, "--actors", "4", "--shards", "2", "--quiet", "--set",
               "hidden_sizes=32,32", "--set", "max_episode_steps=50", "--set", "batch_size=32", "--set",
               "learning_starts=100", "--set", "random_steps=100", "--set", "chunk_size=25", "--set",
               "ratio_tolerance=100", "--set", "checkpoint_every=3", "--set", "remote_timeout=45"]
    command = [sys.executable, "-m", "pe_ddpg", "train", "--episodes", "100000", "--out", str(run), *options]
    deadline = time.monotonic() + 240
    with child_process(command, stderr=subprocess.PIPE) as child:
        while latest_checkpoint(run / "checkpoints") is None or len(ray.util.list_named_actors(True)) < 6:
            assert child.poll() is None and time.monotonic() < deadline, "the run never wrote a checkpoint"
            time.sleep(0.2)
        names = ray.util.list_named_actors(all_namespaces=True)
        assert len(names) == 6, names
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=60)
    # Ray ends a dead driver's actors: none of the run's is left, by name or as a process, and the cluster
    # serves on.
    gone_by = time.monotonic() + 60
    while (ray.util.list_named_actors(all_namespaces=True) or actor_processes()) and time.monotonic() < gone_by:
        time.sleep(0.5)
    assert ray.util.list_named_actors(all_namespaces=True) == [] and actor_processes() == []
    assert sum(node["Alive"] for node in ray.nodes()) == 3
    saved = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    before = [{row.tobytes() for row in buffer._export_state()["rows"][:, :-2]} for buffer in saved.buffers]
    assert sum(map(len, before)) == saved.counters["inserts"] > 0  # the checkpoint holds what it counts
    episodes = saved.episodes_done + 3
    done = subprocess.run([sys.executable, "-m", "pe_ddpg", "train", "--episodes", str(episodes), "--out", str(run),
                           "--resume", *options], capture_output=True, text=True, timeout=240, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    final = read_checkpoint(latest_checkpoint(run / "checkpoints"))  # type: ignore[arg-type]
    assert final.episodes_done == episodes == len(rows(run))
    after = [{row.tobytes() for row in buffer._export_state()["rows"][:, :-2]} for buffer in final.buffers]
    assert all(b <= a for b, a in zip(before, after, strict=True))  # far from full: nothing overwritten
    assert final.counters["inserts"] == sum(map(len, after)) > saved.counters["inserts"]


def test_a_study_loses_a_node_and_every_run_finishes_as_a_local_study_does(
        cluster: LocalCluster, tmp_path: Path) -> None:
    config = preset("default", hidden_sizes=(32, 32), max_episode_steps=50, batch_size=32, learning_starts=100,
                    random_steps=100, episodes=16, checkpoint_every=3)
    specs = [RunSpec(f"seed{seed}", config.replace(seed=seed)) for seed in range(3)]
    run_study(specs, tmp_path / "local", workers=2, progress=False)
    failure: list[BaseException] = []

    def study() -> None:
        try:
            run_study(specs, tmp_path / "cluster", workers=1, progress=False, ray_address=cluster.address)
        except BaseException as error:  # raised again below
            failure.append(error)

    thread = threading.Thread(target=study)
    thread.start()
    try:
        # A worker node running a run that has a checkpoint: removed (from this, the main thread: Ray adds and
        # removes nodes only from there).
        deadline = time.monotonic() + 180
        while True:
            assert thread.is_alive() and time.monotonic() < deadline, "no worker node ran a run past a checkpoint"
            busy = [node for node in cluster.workers
                    if any(command.startswith("ray::_run_task") for command in descendants(node_pid(node)).values())]
            checkpointed = [spec.name for spec in specs
                            if latest_checkpoint(tmp_path / "cluster" / "runs" / spec.name / "checkpoints")]
            if busy and checkpointed:
                cluster.remove_node(busy[0])
                break
            time.sleep(0.1)
    finally:
        thread.join(timeout=300)
    assert not thread.is_alive() and not failure, failure
    cluster.add_node()  # as the next test found it
    # Every run finished once, each episode written once, and gives a local study's episodes: the run that moved
    # resumed from its checkpoint, and a resumed run equals one never stopped.
    for spec in specs:
        assert is_finished(tmp_path / "cluster" / "runs" / spec.name, spec.config)
        moved, stayed = (rows_without_time(tmp_path / where / "runs" / spec.name) for where in ("cluster", "local"))
        assert [int(row["episode"]) for row in moved] == list(range(1, 17))
        assert moved == stayed, spec.name


def test_start_up_waits_for_actors_that_are_starting_and_says_which_were_not_placed(
        cluster: LocalCluster, tmp_path: Path, caplog: pytest.LogCaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    from pe_ddpg.distributed import startup

    monkeypatch.setattr(startup, "_REPORT_EVERY", 2.0)
    # Each actor takes 20 s to make its environment, three times the calls' remote_timeout: the start-up limit is
    # the one that counts, and the wait says what it waits for.
    slow = {**FAST, "env_id": "toy_envs:PeDdpgTest/SlowStart-v0", "remote_timeout": 6.0, "episodes": 2}
    with caplog.at_level(logging.WARNING, logger="pe_ddpg"):
        result = train(preset("default", **slow, startup_timeout=120.0), out=tmp_path / "run", progress=False)
    assert len(result.episodes) == 2
    waits = [m for m in caplog.messages if m.startswith("waiting for ")]
    assert waits and all("(startup_timeout 120 s)" in m for m in waits), caplog.messages
    assert any("actor 0 starting on node " in m for m in waits), waits
    # Too short a limit: the run says they were placed and starting, and the setting to raise; nothing is left.
    # (On a machine this busy the shards, waited for first, may be the ones still starting, or one of them.)
    with pytest.raises(RunError, match=r"did not start within 10 s \(startup_timeout\): (actor|replay shard) [01] "
                                          r"(and (actor|replay shard) 1 were|was) placed and still starting after "
                                          r"\d+ s .*raise startup_timeout"):
        train(preset("default", **slow, startup_timeout=10.0), out=tmp_path / "short", progress=False)
    assert not (tmp_path / "short").exists()
    # Not placed (as Ray's actor table would show them, with no worker process yet): said so, with the
    # cluster's free CPUs.
    monkeypatch.setattr(startup, "_placed", lambda handle: None)
    with pytest.raises(RunError, match=r"(actor|replay shard) 0 and (actor|replay shard) 1 could not be placed: "
                                          r"Ray found no node for them "
                                          r"\(\d+ of the cluster's \d+ CPUs are free; other jobs may hold the rest\)"):
        train(preset("default", **slow, startup_timeout=4.0), out=tmp_path / "short", progress=False)
    deadline = time.monotonic() + 30
    while ray.util.list_named_actors() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.util.list_named_actors() == [] and not (tmp_path / "short").exists()


def rows_without_time(run: Path) -> list[dict[str, str]]:
    return [{key: value for key, value in row.items() if key != "wall_seconds"} for row in rows(run)]


def node_pid(node: Any) -> int:
    """The pid of ``node``'s raylet, whose descendants are the node's workers."""
    return int(node.all_processes["raylet"][0].process.pid)


def actor_processes() -> list[str]:
    """The cluster's worker processes that run a rollout actor or a shard (this test process started the
    cluster: its processes descend from it)."""
    return [command for command in descendants(os.getpid()).values()
            if command.startswith(("ray::RolloutActor", "ray::ReplayShard"))]
