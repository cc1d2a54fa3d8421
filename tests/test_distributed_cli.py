"""The distributed run's edges: its settings and options, the rate limiter, the missing extra, and Ctrl-C in a
driver that started its own Ray cluster (every Ray process it started is gone afterwards)."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import pytest
from pe_ddpg import Config, ConfigError, preset
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint
from pe_ddpg.distributed import init_ray
from pe_ddpg.distributed.actor import actor_sigma
from pe_ddpg.distributed.rate_limiter import SampleToInsertRatio
from pe_ddpg.distributed.routing import Accounts, RemoteCalls, TransitionLedger
from pe_ddpg.distributed.shard import ShardStatus, shard_capacity
from processes import alive, child_process, descendants
from test_cli import TINY, one_line_error, run_cli

DISTRIBUTED = ["--actors", "2", "--shards", "2", "--set", "chunk_size=10", "--set", "remote_timeout=45",
               "--set", "hidden_sizes=8,8", "--set", "max_episode_steps=20", "--set", "learning_starts=20",
               "--set", "batch_size=16", "--quiet"]


def test_the_rate_limiter_lets_the_learner_do_what_the_single_process_loop_does() -> None:
    # batch 4 every 2 steps from step 10 on: 2 samples per insert, min size 10.
    limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size=10)
    updates_at = []
    for step in range(1, 31):
        limiter.inserts = step
        while limiter.can_sample():
            limiter.samples += 4
            updates_at.append(step)
    single_process = [step for step in range(1, 31) if step >= 10 and step % 2 == 0]
    assert updates_at == single_process
    assert limiter.achieved() == pytest.approx(4 * len(updates_at) / 20)
    assert limiter.can_insert(10**9)  # without a tolerance the actors never wait


def test_a_tolerance_makes_the_actors_wait_when_they_run_ahead() -> None:
    limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size=10, tolerance=50.0)
    assert limiter.can_insert(60)  # below min_size everything goes
    limiter.inserts = 40
    assert limiter.lead() == 30.0 and limiter.can_insert(20) and not limiter.can_insert(21)
    assert not limiter.can_insert(10, in_flight=11)  # what is being collected counts already
    limiter.samples = 40  # the learner consumed 20 transitions' worth
    assert limiter.lead() == 10.0 and limiter.can_insert(40)
    assert math.isnan(SampleToInsertRatio(1.0, 5).achieved())
    with pytest.raises(ValueError, match="samples_per_insert must be positive"):
        SampleToInsertRatio(0.0, 5)


def test_the_learner_may_draw_as_many_batches_as_fit_and_agrees_with_can_sample() -> None:
    # A learner prefetching 8 batches of 256 at 1 sample per insert needs a lead of 1,792 transitions for all 8;
    # actors held to 1000 never build it, so it must draw what fits rather than wait for all 8.
    limiter = SampleToInsertRatio(samples_per_insert=1.0, min_size=100, tolerance=1000.0, inserts=1100)
    assert limiter.lead() == 1000.0 and not limiter.can_insert(1)
    assert limiter.batches_allowed(256, most=8) == 4
    assert limiter.batches_allowed(256, pending=3 * 256, most=8) == 1
    assert limiter.batches_allowed(256, pending=4 * 256, most=8) == 0
    assert SampleToInsertRatio(1.0, 100, inserts=99).batches_allowed(1, most=8) == 0  # below min_size
    for samples in range(0, 1200, 37):
        limiter.samples = samples
        for pending in (0, 100, 300):
            allowed = limiter.batches_allowed(64, pending, most=50)
            assert allowed == sum(limiter.can_sample(pending + k * 64) for k in range(50))


def _status(incarnation: str, size: int, added: int, restored: int = 0) -> ShardStatus:
    return ShardStatus(0, incarnation, True, size, float(size), 1.0, added, restored)


def test_the_ledger_counts_what_a_dead_shard_had_taken_since_its_checkpoint_as_lost() -> None:
    ledger = TransitionLedger(shards=1)
    assert ledger.started(0, "a", restored=0) == 0
    ledger.acknowledged(0, "a", 300)  # a checkpoint holds these 300 (added = 300) ...
    ledger.acknowledged(0, "a", 120)  # ... and these 120 came after it
    # Restarted before the driver knew: the new incarnation took 50 before it was given its checkpoint back.
    ledger.acknowledged(0, "b", 50)
    assert ledger.lost() == 0  # nothing is lost until the successor has started
    assert ledger.started(0, "b", restored=300) == 120 and ledger.lost() == 120
    ledger.acknowledged(0, "b", 30)
    # The shard's own count: its checkpoint's 300, the 50 early ones and 30 more; a capacity of 350 overwrote 30.
    accounts = ledger.accounts([_status("b", size=350, added=380, restored=300)])
    assert accounts == Accounts(inserted=500, stored=350, overwritten=30, lost=120) and accounts.balanced
    # A shard that dropped a chunk, or a checkpoint restored twice, shows: the books do not balance.
    assert not ledger.accounts([_status("b", size=350, added=350, restored=300)]).balanced
    # Lost twice in a row, and a resumed run's earlier losses carried on.
    resumed = TransitionLedger(shards=1, inserted=500, lost_before=120)
    resumed.started(0, "c", restored=380)
    resumed.acknowledged(0, "c", 20)
    assert resumed.started(0, "d", restored=380) == 20 and resumed.started(0, "e", restored=380) == 0
    assert resumed.lost() == 140 and resumed.inserted == 520


def test_remote_calls_are_counted_by_kind_and_outcome() -> None:
    calls = RemoteCalls()
    calls.count("failed", "insert")
    calls.count("retried", "insert")
    calls.count("failed", "rollout", 3)
    assert calls.counts == {"insert_failed": 1, "insert_retried": 1, "rollout_failed": 3}
    assert calls.total("failed") == 4 and calls.total("timed_out") == 0


def test_free_actors_far_ahead_of_the_learner_count_as_outrunning_it() -> None:
    limiter = SampleToInsertRatio(samples_per_insert=256.0, min_size=1000)
    limiter.inserts = 500
    assert not limiter.outrun()  # nothing to judge before min_size
    limiter.inserts, limiter.samples = 81_000, 786 * 256  # 2.5 samples per insert, as a free Pendulum run did
    assert limiter.outrun()
    limiter.samples = 80_000 * 64  # a quarter of the target
    assert not limiter.outrun()
    held = SampleToInsertRatio(samples_per_insert=256.0, min_size=1000, tolerance=1000.0, inserts=81_000)
    assert not held.outrun()  # with a tolerance the actors wait instead


@pytest.mark.parametrize(("changes", "message"), [
    ({"actors": 0}, "actors must be positive"),
    ({"actors": 2, "shards": 0}, "shards must be positive"),
    ({"shards": 2}, "shards: only for a distributed run"),
    ({"ray_address": "auto"}, "ray_address: only for a distributed run"),
    ({"ratio_tolerance": 100.0}, "ratio_tolerance: only for a distributed run"),
    ({"ratio_tolerance": None}, "ratio_tolerance: only for a distributed run"),
    ({"actors": 2, "ratio_tolerance": 10.0}, "ratio_tolerance must be at least chunk_size (50)"),
    ({"actors": 2, "chunk_size": 2000}, "ratio_tolerance must be at least chunk_size (2000)"),
    ({"actors": 2, "shards": 5, "buffer_size": 4, "batch_size": 4}, "shards (5) is larger than buffer_size (4)"),
    ({"actors": 2, "chunk_size": 0}, "chunk_size must be positive"),
    ({"actors": 2, "samples_per_insert": -1.0}, "samples_per_insert must be positive"),
    ({"actors": 2, "actor_noise_spread": 0.5}, "actor_noise_spread must be a finite number >= 1"),
    ({"actors": 2, "ray_address": " "}, "ray_address must not be empty"),
    ({"device": "tpu"}, "device must be one of cpu, cuda"),
])
def test_distributed_settings_are_checked(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        preset("default", **changes)


def test_shards_split_the_capacity_and_actors_spread_their_noise() -> None:
    config = preset("default", actors=4, shards=3, buffer_size=10, batch_size=4)
    assert [shard_capacity(config, k) for k in range(3)] == [4, 3, 3]
    sigmas = [actor_sigma(config, i) for i in range(4)]
    assert sigmas[0] == pytest.approx(0.05) and sigmas[-1] == pytest.approx(0.2)
    assert math.prod(sigmas) == pytest.approx(0.1 ** 4)  # geometric around noise_sigma
    assert actor_sigma(config.replace(actors=1), 0) == 0.1


def test_the_options_reach_the_config() -> None:
    from pe_ddpg.cli import _parser, config_from_options

    options = _parser().parse_args(["train", "--actors", "3", "--shards", "2", "--ray-address", "auto",
                                    "--ratio-tolerance", "500", "--set", "device=cpu"])
    config = config_from_options(options)
    assert (config.actors, config.shards, config.ray_address, config.ratio_tolerance) == (3, 2, "auto", 500.0)
    assert config_from_options(_parser().parse_args(["train"])).actors is None
    # The default holds the replay ratio; --free-actors lets the actors run as in Ape-X.
    assert config_from_options(_parser().parse_args(["train", "--actors", "2"])).ratio_tolerance == 1000.0
    assert config_from_options(_parser().parse_args(["train", "--actors", "2", "--free-actors"])).ratio_tolerance \
        is None
    with pytest.raises(SystemExit):  # one or the other
        _parser().parse_args(["train", "--actors", "2", "--free-actors", "--ratio-tolerance", "500"])
    assert Config.parse_setting("actors=none") == ("actors", None)
    assert Config.parse_setting("ratio_tolerance=1e3") == ("ratio_tolerance", 1000.0)
    assert Config.parse_setting("ratio_tolerance=none") == ("ratio_tolerance", None)
    assert Config.parse_setting("ray_address=ray://head:10001") == ("ray_address", "ray://head:10001")


def test_without_ray_actors_exit_with_one_line_naming_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets without the extra
    code, _, err = run_cli(["train", "--actors", "2", "--out", str(tmp_path / "run"), *TINY], capsys)
    one_line_error(code, err, 2, "actors=2 needs Ray, an optional dependency: pip install 'pe-ddpg[ray]'")
    code, _, err = run_cli(["reproduce", "--out", str(tmp_path / "study"), "--seeds", "1", "--episodes", "1",
                            "--ray-address", "auto", "--quiet"], capsys)
    one_line_error(code, err, 2, "--ray-address needs Ray, an optional dependency: pip install 'pe-ddpg[ray]'")
    code, _, err = run_cli(["study", "--out", str(tmp_path / "compare"), "--tasks", "Pendulum-v1", "--seeds", "1",
                            "--steps", "20", "--ray-address", "auto", "--quiet"], capsys)
    one_line_error(code, err, 2, "--ray-address needs Ray, an optional dependency: pip install 'pe-ddpg[ray]'")
    assert list(tmp_path.iterdir()) == []


class _StoppedError(Exception):
    pass


class _RayStartingUp(types.ModuleType):
    """What init_ray needs of Ray: init installs Ray's SIGTERM handler (sys.exit), as ray.init does, and takes
    a SIGTERM while it starts if asked to."""

    def __init__(self, sigterm_while_starting: bool, calls: list[str]) -> None:
        super().__init__("ray")
        self.sigterm_while_starting, self.calls = sigterm_while_starting, calls

    def init(self, **options: object) -> None:
        self.calls.append("init")
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))
        if self.sigterm_while_starting:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs at once, in this thread, and ends the sleep

    def shutdown(self) -> None:
        self.calls.append("shutdown")


@pytest.mark.parametrize("sigterm_while_starting", [
    False,
    pytest.param(True, marks=pytest.mark.skipif(sys.platform == "win32", reason="on Windows, os.kill ends the process "
                                                "at once, with no handler")),
])
def test_ray_init_keeps_the_callers_sigterm_handler(sigterm_while_starting: bool) -> None:
    calls: list[str] = []

    def callers_handler(signum: int, frame: object) -> None:
        calls.append("caller's handler")
        raise _StoppedError

    previous = signal.signal(signal.SIGTERM, callers_handler)
    try:
        ray = _RayStartingUp(sigterm_while_starting, calls)
        if sigterm_while_starting:
            with pytest.raises(_StoppedError):
                init_ray(ray)
            assert calls == ["init", "shutdown", "caller's handler"]
        else:
            init_ray(ray)
            assert calls == ["init"]
        assert signal.getsignal(signal.SIGTERM) is callers_handler
        # Without a handler of the caller's, Ray's stays.
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        init_ray(_RayStartingUp(False, calls))
        assert callable(signal.getsignal(signal.SIGTERM))
    finally:
        signal.signal(signal.SIGTERM, previous)


@pytest.mark.parametrize(("stop", "code", "said"), [
    # Ctrl-C on a terminal signals the whole foreground process group, Ray's processes included.
    (lambda pid: os.killpg(pid, signal.SIGINT), 130, "interrupted"),
    # A process manager (kill, systemd, a batch scheduler) signals the driver alone; Ray's own SIGTERM handler
    # would exit it without the run's checkpoint.
    (lambda pid: os.kill(pid, signal.SIGTERM), 143, "terminated"),
], ids=["ctrl-c", "sigterm"])
@pytest.mark.slow
def test_a_stop_writes_a_checkpoint_and_leaves_no_ray_process_running(
        tmp_path: Path, stop: Callable[[int], None], code: int, said: str) -> None:
    pytest.importorskip("ray")
    run = tmp_path / "run"
    # No periodic checkpoint: the one found afterwards is Ctrl-C's.
    command = [sys.executable, "-m", "pe_ddpg", "train", "--episodes", "100000", "--out", str(run),
               "--set", "checkpoint_every=100000", *DISTRIBUTED]
    started: dict[int, str] = {}
    deadline = time.monotonic() + 180
    with child_process(command, stderr=subprocess.PIPE) as child:
        while _episodes(run) < 5:
            assert child.poll() is None and time.monotonic() < deadline, "the run never finished 5 episodes"
            started.update(descendants(child.pid))
            time.sleep(0.2)
        started.update(descendants(child.pid))
        sent = time.monotonic()
        stop(child.pid)
        _, err = child.communicate(timeout=120)
        took = time.monotonic() - sent
        assert child.returncode == code, err
        if code == 143:
            assert took < 30.0  # Slurm's wait between SIGTERM and SIGKILL
        assert err.endswith(f"pe-ddpg: {said} (a run continues from its last checkpoint with --resume)\n"), err
        ray_processes = {pid: command for pid, command in started.items()
                         if "raylet" in command or "gcs_server" in command or command.startswith("ray::")}
        commands = " ".join(ray_processes.values())
        assert "raylet" in commands and "gcs_server" in commands and "RolloutActor" in commands, started
        # The local cluster is on the loopback address only.
        assert "--node_ip_address=127.0.0.1 " in commands and "--node-ip-address=127.0.0.1 " in commands, commands
        # Ray's workers end on their own once the raylet has gone (SIGTERM signals the driver alone): soon after.
        left = {pid: command for pid, command in ray_processes.items() if alive(pid)}
        gone_by = time.monotonic() + 30
        while left and time.monotonic() < gone_by:
            time.sleep(0.2)
            left = {pid: command for pid, command in left.items() if alive(pid)}
        assert left == {}, left
    checkpoint = latest_checkpoint(run / "checkpoints")
    assert checkpoint is not None
    saved = read_checkpoint(checkpoint)
    assert saved.episodes_done == _episodes(run) >= 5
    # Inserts on their way when the stop came are waited for, and the signal waits while an answer is booked: the
    # shards hold exactly what the checkpoint counts.
    assert len(saved.buffers) == 2 and sum(len(b) for b in saved.buffers) == saved.counters["inserts"] > 0
    if code != 143:
        return  # the same checkpoint either way: resuming from it is shown once, after SIGTERM (a Ray start saved)
    # --resume with the budget alone: the run's own settings, its actors and shards among them.
    done = subprocess.run([sys.executable, "-m", "pe_ddpg", "train", "--episodes", str(saved.episodes_done + 2),
                           "--out", str(run), "--resume"], capture_output=True, text=True, check=False, timeout=180)
    assert done.returncode == 0 and f"{saved.episodes_done + 2} episodes" in done.stdout, done.stderr
    assert "samples per inserted transition" in done.stdout
    inserted, stored = (int(done.stdout.split(word)[0].split()[-1]) for word in (" inserted = ", " stored + "))
    assert inserted == stored > saved.counters["inserts"]  # the ledger goes on from the checkpoint's
    assert [int(row["episode"]) for row in _rows(run)] == list(range(1, saved.episodes_done + 3))


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "episodes.csv").open() as handle:
        return list(csv.DictReader(handle))


def _episodes(run: Path) -> int:
    try:
        return len(_rows(run))
    except FileNotFoundError:
        return 0


def test_config_files_of_earlier_versions_with_strict_ratio_still_load() -> None:
    # Before ratio_tolerance, strict_ratio (None: free actors) was written into every config.json and checkpoint;
    # results/ holds such runs, and a study must still see them as finished.
    old = Config().to_dict()
    old.pop("ratio_tolerance")
    single = Config.from_dict({**old, "strict_ratio": None})
    assert single == Config()
    assert single.computes_the_same_as(Config())
    free = Config.from_dict({**old, "actors": 2, "strict_ratio": None})
    held = Config.from_dict({**old, "actors": 2, "strict_ratio": 500.0})
    assert (free.ratio_tolerance, held.ratio_tolerance) == (None, 500.0)
