"""The driver of a distributed run: connects to Ray, starts shards and actors, runs the learner, keeps the books.

``pe_ddpg.train(config)`` comes here when ``config.actors`` is set. The driver
process is the learner (its Agent on ``config.device``); between updates it
hands out rollout calls (two in flight per actor, so an actor never waits for
the driver), hands every finished episode to the run's lifecycle (pe_ddpg.lifecycle, which
records it, evaluates and checkpoints), and syncs the weights. An interrupt
ends the run at the next moment its books agree, with a checkpoint, and stops
every Ray process the run started.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import ray
import torch
from ray.actor import ActorHandle
from ray.exceptions import RayActorError, RayError, RayTaskError
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from ..agent import Agent
from ..buffers import load_buffer, make_buffer
from ..checkpoint import Checkpoint, CheckpointError, shard_file
from ..config import Config
from ..envs import episode_step_limit, flat_sizes, make_env
from ..errors import RunError
from ..lifecycle import RunLifecycle, Snapshot
from ..run_folder import TrainResult
from ..stats import BetaSchedule, UpdateStats, episode_record
from . import init_ray
from .actor import RolloutActor, RolloutReport, Weights
from .learner import Learner, ShardedReplay
from .rate_limiter import SampleToInsertRatio
from .routing import Accounts, ChunkRouter, RemoteCalls, TransitionLedger
from .shard import Chunk, ReplayShard, SavedShard, shard_buffer, shard_capacity
from .startup import StartError, Starting, wait_until_started

__all__ = ["train_distributed"]

_log = logging.getLogger("pe_ddpg")
# Rollout calls queued at each actor: while it runs one, the next is already there.
_IN_FLIGHT = 2
# Seconds the driver waits for an actor's work when the learner has nothing to do.
_IDLE_WAIT = 0.02
# Seconds before an actor whose call failed is given work again (Ray restarts it meanwhile).
_RETRY_AFTER = 1.0
# Independent random streams of the run's seed, as spawn keys (stream, index) of
# numpy's SeedSequence; actor i's is (ACTOR_STREAM = 1, i), in .actor.
SHARD_STREAM, LEARNER_STREAM = 2, 3


def train_distributed(config: Config, life: RunLifecycle) -> TrainResult:
    """pe_ddpg.train for ``config.actors`` actors on Ray, its run's life kept by ``life``."""
    env = make_env(config)
    try:
        steps_per_episode = episode_step_limit(env, config)
        obs_dim, act_dim = flat_sizes(env)
    finally:
        env.close()
    torch.manual_seed(config.seed)  # torch's threads and subnormal flushing are set by pe_ddpg.train
    agent = Agent.from_config(config, obs_dim, act_dim)
    checkpoint = life.checkpoint
    if checkpoint is not None:
        if len(checkpoint.buffers) != config.shards:
            raise CheckpointError(f"cannot resume from {checkpoint.path}: it holds {len(checkpoint.buffers)} "
                                  f"replay shard(s), this run has shards={config.shards}")
        agent.load_state_dict(checkpoint.agent_state)
        torch.set_rng_state(checkpoint.torch_rng)
    with life.open(), _cluster(config.ray_address):
        run = _Run(config, agent, life, obs_dim, act_dim, steps_per_episode)
        try:
            return run.train()
        finally:
            run.stop()


@contextmanager
def _cluster(address: str | None) -> Iterator[None]:
    """Ray connected for the run: a local cluster started and stopped here (address None), or one joined."""
    if ray.is_initialized():  # the caller's own connection: used as it is and left as it was
        yield
        return
    try:
        # "local" starts a new cluster even where RAY_ADDRESS or a running one would be found.
        init_ray(ray, address=address or "local", include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING, configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError) as error:
        where = "start a local Ray cluster" if address is None else f"connect to the Ray cluster at {address!r}"
        raise RunError(f"cannot {where}: {error}") from None
    host = ray.get_runtime_context().gcs_address.rpartition(":")[0]
    if address is None and host != "127.0.0.1":
        _log.warning("the local Ray cluster listens on %s, not only on 127.0.0.1: Ray was imported before "
                     "pe_ddpg.distributed, which sets RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 for it", host)
    try:
        yield
    finally:
        ray.shutdown()


@dataclass
class _Rollout:
    """A rollout call sent to an actor: its chunk's reference, and when it could have started."""

    chunk: ray.ObjectRef[Chunk | None]
    started: float


@dataclass
class _ActorSlot:
    """The driver's books on one rollout actor."""

    handle: ActorHandle[RolloutActor]
    in_flight: dict[ray.ObjectRef[RolloutReport], _Rollout] = field(default_factory=dict)
    """Rollout calls sent and not yet answered, by their report's reference."""
    incarnation: str | None = None
    failing: bool = False
    """A failed call was reported and no later incarnation has answered since (one warning per failure)."""
    failed_incarnation: str | None = None
    """The incarnation the driver knew when it reported the failure: its late answers do not end the failure."""
    rng_states: dict[str, Any] | None = None
    idle_until: float = 0.0


class _Run:
    """One distributed run, from its shards and actors to its last checkpoint."""

    def __init__(self, config: Config, agent: Agent, life: RunLifecycle, obs_dim: int, act_dim: int,
                 steps_per_episode: int) -> None:
        self.config, self.agent, self.life = config, agent, life
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.beta_at = BetaSchedule.of_run(config, steps_per_episode)
        checkpoint = life.checkpoint
        counters = checkpoint.counters if checkpoint is not None else {}
        rng_states = checkpoint.rng_states if checkpoint is not None else {}
        self.total_steps = life.total_steps
        """Steps the actors have reported, the unfinished episodes' included."""
        self.accounts: Accounts | None = None
        self.limiter = SampleToInsertRatio(
            config.samples_per_insert or config.batch_size / config.replay_period, max(config.learning_starts, 1),
            config.ratio_tolerance, inserts=counters.get("inserts", 0), samples=counters.get("samples", 0))
        sampling_rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(LEARNER_STREAM,)))
        if "learner" in rng_states:
            sampling_rng.bit_generator.state = rng_states["learner"]
        self.calls = RemoteCalls()
        self.ledger = TransitionLedger(config.shards, inserted=counters.get("inserts", 0),
                                       lost_before=counters.get("lost", 0))
        # Named for a look from outside (ray.util.list_named_actors): <run>/shard<k>, <run>/actor<i>. Spread over
        # the cluster's nodes, the shards first: a node that is lost takes as few of them as it can.
        token = uuid.uuid4().hex[:8]
        placements = _spread(config.shards + (config.actors or 0))
        shard_class = ray.remote(max_restarts=-1, max_task_retries=0)(ReplayShard)
        self.shards = [cast(ActorHandle[ReplayShard], shard_class.options(
            name=f"{token}/shard{k}", scheduling_strategy=placements[k]).remote(
            k, config, obs_dim, act_dim, int(np.random.SeedSequence(config.seed, spawn_key=(SHARD_STREAM, k))
                                              .generate_state(1, np.uint64)[0])))
            for k in range(config.shards)]
        self.actors: list[_ActorSlot] = []
        # A run that fails to start (a shard or actor that never answers) ends what it made: on a cluster it
        # joined, those would outlive it.
        try:
            self.replay = ShardedReplay(self.shards, batch_size=config.batch_size, prioritized=config.prioritized,
                                        rng=sampling_rng, timeout=config.remote_timeout, saved_shard=self._saved_shard,
                                        ledger=self.ledger, calls=self.calls)
            self.replay.start([_saved(checkpoint, k) for k in range(config.shards)] if checkpoint is not None
                              else [None] * config.shards, limit=config.startup_timeout)
            self.router = ChunkRouter(self.shards, self.ledger, self.calls, serving=self.replay.serving,
                                      timeout=config.remote_timeout)
            actor_class = ray.remote(max_restarts=-1, max_task_retries=0)(RolloutActor)
            saved_states: list[dict[str, Any] | None] = rng_states.get("actors", [])
            states = [saved_states[i] if i < len(saved_states) else None for i in range(config.actors or 0)]
            self.actors = [_ActorSlot(cast(ActorHandle[RolloutActor], actor_class.options(
                name=f"{token}/actor{i}", scheduling_strategy=placements[config.shards + i]).remote(i, config, state)),
                rng_states=state) for i, state in enumerate(states)]
            self._wait_for_actors()
            self.stats = UpdateStats()
            self._next_actor = 0
            self.learner = Learner(agent, self.replay, self.limiter, prefetch=config.learner_prefetch)
            self.learner.updates = counters.get("updates", 0)
            self._publish()
        except BaseException:
            if hasattr(self, "learner"):
                self.learner.close()
            self._kill_remote()
            raise

    def _wait_for_actors(self) -> None:
        """Until every actor has started (within startup_timeout): its first rollout is then bound by remote_timeout
        alone. An actor whose constructor raised (an environment that cannot be made there) ends the run with
        that error, as a single-process run would."""
        waiting = {f"actor {i}": Starting(slot.handle, slot.handle.node_id.remote())
                   for i, slot in enumerate(self.actors)}
        try:
            wait_until_started(waiting, self.config.startup_timeout)
        except StartError as failed:
            error = failed.error
            if isinstance(error, RayTaskError):
                raise error.as_instanceof_cause() from None  # type: ignore[no-untyped-call]
            if isinstance(error, RayActorError) and error.actor_init_failed:
                raise error from None
            raise RunError(f"{failed.name} did not start: {str(error).strip().splitlines()[0][:200]}") from None

    # ---------------------------------------------------------------- the run

    def train(self) -> TrainResult:
        # Evaluations run on the driver between learner steps: the agent is still while it plays.
        with self.life.collecting(act=self.agent.act, paused=nullcontext, snapshot=self._snapshot):
            while self.life.going():
                self._launch()
                busy = self._learn()
                self._take_reports(wait=0.0 if busy else _IDLE_WAIT)
                self.router.poll()
                self.limiter.inserts = self.ledger.inserted  # one count of the inserts: the ledger's
        self.accounts = self._accounts()
        self._warn_if_outrun()
        metrics = {"updates": float(self.learner.updates), "inserts": float(self.limiter.inserts),
                   "samples_per_insert": self.limiter.achieved(),
                   "target_samples_per_insert": self.limiter.samples_per_insert,
                   "lost_in_transit": float(self.router.lost_in_transit)}
        if self.accounts is not None:
            metrics.update(stored=float(self.accounts.stored), overwritten=float(self.accounts.overwritten),
                           lost=float(self.accounts.lost))
        metrics.update({f"calls_{key}": float(count) for key, count in sorted(self.calls.counts.items())})
        return self.life.result(self.agent, metrics)

    def _warn_if_outrun(self) -> None:
        """Free actors on a fast simulator collect far more than the learner can use: say so, and what holds the
        ratio, rather than let a run that barely trained pass for a finished one."""
        achieved, target = self.limiter.achieved(), self.limiter.samples_per_insert
        if self.limiter.outrun():
            _log.warning("the actors outran the learner: %d updates for %d transitions, %.3g samples per inserted "
                         "transition against the target %g; on a fast simulator, a ratio_tolerance (the default, "
                         "without --free-actors) holds the target (docs/guide/distributed.md)", self.learner.updates,
                         self.limiter.inserts, achieved, target)

    def stop(self) -> None:
        """End the learner's thread, and every actor and shard of the run (on a cluster it joined, they would
        outlive it otherwise)."""
        self.learner.close()
        self._kill_remote()

    def _kill_remote(self) -> None:
        for handle in [slot.handle for slot in self.actors] + self.shards:
            ray.kill(handle, no_restart=True)

    # ---------------------------------------------------------------- actors

    def _launch(self) -> None:
        """Keep every actor busy, as far as the rate limiter lets them: one call each first, then a second, taking
        the actors in turn so that none is left waiting when calls are scarce."""
        now = time.monotonic()
        chunk = self.config.chunk_size
        count = len(self.actors)
        for depth in range(_IN_FLIGHT):
            for index in [(self._next_actor + offset) % count for offset in range(count)]:
                slot = self.actors[index]
                if len(slot.in_flight) > depth or now < slot.idle_until:
                    continue
                in_flight = sum(len(s.in_flight) for s in self.actors) * chunk + self.router.pending
                if not self.limiter.can_insert(chunk, in_flight):
                    return
                random_actions = self.total_steps + in_flight < self.config.random_steps
                report, chunk_ref = slot.handle.rollout.options(num_returns=2).remote(self.weights, random_actions)
                slot.in_flight[report] = _Rollout(chunk_ref, now)
                self._next_actor = (index + 1) % count

    def _take_reports(self, wait: float) -> None:
        """Book the rollout calls that have answered (waiting up to ``wait`` seconds for one)."""
        refs = [ref for slot in self.actors for ref in slot.in_flight]
        ready, _ = ray.wait(refs, num_returns=1, timeout=wait) if refs else ([], [])
        if ready:
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        now = time.monotonic()
        for index, slot in enumerate(self.actors):
            for ref in [ref for ref in slot.in_flight if ref in ready]:
                if self.life.episodes_done >= self.life.stop_at:
                    return  # the last checkpoint is written: what came after it goes to no shard, and the books agree
                call = slot.in_flight.pop(ref)
                try:
                    report = ray.get(ref, timeout=self.config.remote_timeout)
                except RayError as error:
                    self._actor_failed(index, slot, error)
                    continue
                if slot.in_flight:  # the next call starts now
                    next(iter(slot.in_flight.values())).started = now
                if report.transitions:
                    self.router.send(call.chunk, report.transitions)
                self._book(index, slot, report)
            if slot.in_flight and now - min(call.started for call in slot.in_flight.values()) > \
                    self.config.remote_timeout:
                self.calls.count("timed_out", "rollout")
                _log.warning("actor %d gave no answer within %g s (remote_timeout); restarting it", index,
                             self.config.remote_timeout)
                ray.kill(slot.handle, no_restart=False)
                slot.in_flight.clear()
                slot.idle_until = now + _RETRY_AFTER

    def _actor_failed(self, index: int, slot: _ActorSlot, error: Exception) -> None:
        # An exception raised by the rollout (the environment's step, say) or by the actor's constructor would be
        # raised again by every retry: the run ends with it, as a single-process run would. A lost actor process
        # is Ray's to restart.
        if isinstance(error, RayTaskError):
            raise error.as_instanceof_cause()  # type: ignore[no-untyped-call]
        if isinstance(error, RayActorError) and error.actor_init_failed:
            raise error
        self.calls.count("failed", "rollout")
        if not slot.failing:
            _log.warning("actor %d failed (%s); Ray restarts it and the run goes on", index,
                         str(error).strip().splitlines()[0][:160])
            slot.failing, slot.failed_incarnation = True, slot.incarnation
        slot.idle_until = time.monotonic() + _RETRY_AFTER

    def _book(self, index: int, slot: _ActorSlot, report: RolloutReport) -> None:
        if slot.incarnation is not None and slot.incarnation != report.incarnation and not slot.failing:
            _log.warning("actor %d was restarted; the run goes on", index)
        if slot.failing and report.incarnation != slot.failed_incarnation:
            slot.failing = False  # the restarted actor answers: a later failure is another one
        slot.incarnation = report.incarnation
        slot.rng_states = report.rng_states
        self.total_steps += report.steps
        if report.weight_fetches_failed:
            self.calls.count("failed", "weights", report.weight_fetches_failed)
        for episode in report.episodes:
            if self.life.episodes_done >= self.life.stop_at:
                break  # its transitions are stored; the run has all the episodes it asked for
            record = episode_record(self.life.episodes_done + 1, episode.episode_return, episode.steps,
                                    self.total_steps, episode.wall_seconds, self.stats)
            record.update(actor=episode.actor, updates=self.learner.updates,
                          samples_per_insert=self.limiter.achieved())
            self.stats = UpdateStats()
            self.life.episode_ended(record)

    # ---------------------------------------------------------------- learner

    def _learn(self) -> bool:
        """One learner step, if one may run; whether it did."""
        beta = self.beta_at(self.total_steps)
        update = self.learner.step(beta)
        if update is None:
            return False
        self.stats.record(update, beta)
        if self.learner.updates % self.config.weight_sync_every == 0:
            self._publish()
        return True

    def _publish(self) -> None:
        version = self.learner.updates
        self.weights = Weights(version, [ray.put(self.agent.network_state_dict())])

    # ---------------------------------------------------------------- checkpoints

    def _snapshot(self, final: bool) -> Snapshot:
        if final:  # a shard killed near the end is waited for: the last checkpoint holds its own
            # Its answers already in are booked first: a shard that took a chunk and then died lost it, and the
            # restart counts that loss only if the chunk's acknowledgement is on the books by then.
            self.router.settle(self.config.remote_timeout)
            with self.learner.lock:
                self.replay.recover(self.config.remote_timeout)
        # Every insert sent has answered first, so that the shards hold exactly what the ledger counts.
        self.router.settle(self.config.remote_timeout)
        self.limiter.inserts = self.ledger.inserted
        # A shard that cannot be read now (down, or too slow) keeps what the last checkpoint held of it.
        with self.learner.lock:  # the prefetching thread draws nothing meanwhile
            snapshots = self.replay.snapshots()
            rng_states = {"learner": self.replay.rng.bit_generator.state,
                          "actors": [slot.rng_states for slot in self.actors]}
        saved = [snapshot if snapshot is not None else self._saved_shard(k) or self._empty_shard(k)
                 for k, snapshot in enumerate(snapshots)]
        counters = {"updates": self.learner.updates, "samples": self.limiter.samples, "inserts": self.ledger.inserted,
                    "lost": self.ledger.lost(), **{f"shard{k}_added": shard.added for k, shard in enumerate(saved)}}
        return Snapshot(self.total_steps, self.agent.state_dict(), [shard.buffer for shard in saved], rng_states,
                        counters)

    def _saved_shard(self, k: int) -> SavedShard | None:
        """Shard k in the run's last checkpoint (None before the first)."""
        if self.life.last_checkpoint is None:
            return None
        buffer = shard_buffer(load_buffer(self.life.last_checkpoint / shard_file(k)))
        return SavedShard(buffer, self.life.last_counters.get(f"shard{k}_added", len(buffer)))

    def _empty_shard(self, k: int) -> SavedShard:
        return SavedShard(shard_buffer(make_buffer(self.config, self.obs_dim, self.act_dim, seed=k,
                                                   capacity=shard_capacity(self.config, k))), 0)

    def _accounts(self) -> Accounts | None:
        """The ledger against the shards' counts (after the last checkpoint: every insert has answered); None, with
        a warning, when a shard does not answer or is restarting, and a warning when it does not balance."""
        statuses = self.replay.statuses()
        if any(status is None or not status.started for status in statuses):
            _log.warning("the transitions could not be accounted for: a replay shard did not answer or was "
                         "restarting when the run ended")
            return None
        accounts = self.ledger.accounts([status for status in statuses if status is not None])
        if not accounts.balanced:
            _log.warning("the transitions do not balance: %d inserted, %d stored + %d overwritten + %d lost",
                         accounts.inserted, accounts.stored, accounts.overwritten, accounts.lost)
        return accounts


def _spread(count: int) -> list[Any]:
    """Where each of ``count`` actors goes: the cluster's living nodes with a CPU in turn, each as a soft preference
    (Ray places one elsewhere when its node cannot take it, and restarts it elsewhere when its node is lost).

    Ray's own "SPREAD" strategy is a best effort that can leave a node holding several of them while another
    holds none (docs/guide/distributed.md); Ray's default packs a node until it is half busy.
    """
    living = [node for node in ray.nodes()  # type: ignore[no-untyped-call]
              if node.get("Alive") and node.get("Resources", {}).get("CPU", 0) > 0]
    nodes = sorted(living, key=lambda node: not node.get("Resources", {}).get("node:__internal_head__"))
    if not nodes:
        return ["SPREAD"] * count
    return [NodeAffinitySchedulingStrategy(nodes[i % len(nodes)]["NodeID"], soft=True) for i in range(count)]


def _saved(checkpoint: Checkpoint, k: int) -> SavedShard:
    """Shard k of a distributed checkpoint (one written before shards counted what they added holds no
    overwritten transitions as far as the ledger knows)."""
    buffer = shard_buffer(checkpoint.buffers[k])
    return SavedShard(buffer, checkpoint.counters.get(f"shard{k}_added", len(buffer)))
