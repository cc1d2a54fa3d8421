"""The driver of a distributed run: connects to Ray, starts shards and actors, runs the learner, keeps the books.

``pe_ddpg.train(config)`` comes here when ``config.actors`` is set. The driver
process is the learner (its Agent on ``config.device``); between updates it
hands out rollout calls (two in flight per actor, so an actor never waits for
the driver), writes every finished episode to episodes.csv, syncs the weights
and writes checkpoints. Ctrl-C writes a checkpoint and stops every Ray process
the run started.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import ray
import torch
from ray.actor import ActorHandle
from ray.exceptions import RayActorError, RayError, RayTaskError

from ..agent import Agent
from ..buffers import load_buffer, make_buffer
from ..checkpoint import Checkpoint, CheckpointError, read_checkpoint, read_newest_intact, shard_file, write_checkpoint
from ..config import Config, ConfigError
from ..envs import episode_step_limit, flat_sizes, make_env
from ..evaluate import PeriodicEvaluation
from ..progress import RunProgress, progress_style
from ..run_folder import RunFolder, TrainResult, default_run_path, require_resumable
from ..stats import BetaSchedule, UpdateStats, episode_record
from . import init_ray
from .actor import RolloutActor, RolloutReport, Weights
from .learner import Learner, ShardedReplay
from .rate_limiter import SampleToInsertRatio
from .shard import Buffer, ReplayShard, shard_buffer, shard_capacity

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


def train_distributed(config: Config, *, out: str | Path | None, resume: bool, progress: bool | None,
                      stop_after: int | None, on_episode: Callable[[dict[str, float]], None] | None) -> TrainResult:
    """pe_ddpg.train for ``config.actors`` actors on Ray (see pe_ddpg.train for the arguments)."""
    env = make_env(config)
    try:
        steps_per_episode = episode_step_limit(env, config)
        obs_dim, act_dim = flat_sizes(env)
    finally:
        env.close()
    torch.manual_seed(config.seed)  # torch's threads and subnormal flushing are set by pe_ddpg.train
    agent = Agent.from_config(config, obs_dim, act_dim)
    path = Path(out) if out is not None else default_run_path(config)
    checkpoint = read_newest_intact(path / "checkpoints", read_checkpoint) if resume else None
    if resume:
        require_resumable(path, config, checkpoint)
    if checkpoint is not None:
        if len(checkpoint.buffers) != config.shards:
            raise CheckpointError(f"cannot resume from {checkpoint.path}: it holds {len(checkpoint.buffers)} "
                                  f"replay shard(s), this run has shards={config.shards}")
        agent.load_state_dict(checkpoint.agent_state)
        torch.set_rng_state(checkpoint.torch_rng)
    episodes_done = checkpoint.episodes_done if checkpoint is not None else 0
    # On resume, episodes after the checkpoint (or all, without one) are done again.
    folder = RunFolder.create(path, config, resume=resume, episodes_done=episodes_done)
    run: _Run | None = None
    try:
        with _cluster(config.ray_address):
            run = _Run(config, agent, folder, checkpoint, obs_dim, act_dim, steps_per_episode)
            try:
                return run.train(progress=progress, stop_after=stop_after, on_episode=on_episode)
            finally:
                run.stop()
    except BaseException:
        if run is None or run.episodes_done == episodes_done:
            folder.discard()  # a run that failed before its first episode leaves no folder behind
        raise
    finally:
        folder.close()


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
        raise ConfigError(f"cannot {where}: {error}") from None
    host = ray.get_runtime_context().gcs_address.rpartition(":")[0]
    if address is None and host != "127.0.0.1":
        _log.warning("the local Ray cluster listens on %s, not only on 127.0.0.1: Ray was imported before "
                     "pe_ddpg.distributed, which sets RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 for it", host)
    try:
        yield
    finally:
        ray.shutdown()


@dataclass
class _ActorSlot:
    """The driver's books on one rollout actor."""

    handle: ActorHandle[RolloutActor]
    in_flight: dict[ray.ObjectRef[RolloutReport], float] = field(default_factory=dict)
    """Rollout calls sent and not yet answered, with when the oldest of them could have started."""
    incarnation: str | None = None
    failing: bool = False
    """A failed call was reported and no later incarnation has answered since (one warning per failure)."""
    failed_incarnation: str | None = None
    """The incarnation the driver knew when it reported the failure: its late answers do not end the failure."""
    rng_states: dict[str, Any] | None = None
    idle_until: float = 0.0


class _Run:
    """One distributed run, from its shards and actors to its last checkpoint."""

    def __init__(self, config: Config, agent: Agent, folder: RunFolder, checkpoint: Checkpoint | None, obs_dim: int,
                 act_dim: int, steps_per_episode: int) -> None:
        self.config, self.agent, self.folder = config, agent, folder
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.beta_at = BetaSchedule.of_run(config, steps_per_episode)
        counters = checkpoint.counters if checkpoint is not None else {}
        rng_states = checkpoint.rng_states if checkpoint is not None else {}
        self.episodes_done = checkpoint.episodes_done if checkpoint is not None else 0
        self.total_steps = checkpoint.total_steps if checkpoint is not None else 0
        self.last_checkpoint = checkpoint.path if checkpoint is not None else None
        self.limiter = SampleToInsertRatio(
            config.samples_per_insert or config.batch_size / config.replay_period, max(config.learning_starts, 1),
            config.ratio_tolerance, inserts=counters.get("inserts", 0), samples=counters.get("samples", 0))
        sampling_rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(LEARNER_STREAM,)))
        if "learner" in rng_states:
            sampling_rng.bit_generator.state = rng_states["learner"]
        # On the driver, between learner steps: the agent is still while it plays.
        self.evaluation = PeriodicEvaluation(config, folder) if config.eval_every is not None else None
        # Named for a look from outside (ray.util.list_named_actors): <run>/shard<k>, <run>/actor<i>.
        token = uuid.uuid4().hex[:8]
        shard_class = ray.remote(max_restarts=-1, max_task_retries=0)(ReplayShard)
        shard_names = [f"{token}/shard{k}" for k in range(config.shards)]
        self.shards = [cast(ActorHandle[ReplayShard], shard_class.options(name=shard_names[k]).remote(
            k, config, obs_dim, act_dim, int(np.random.SeedSequence(config.seed, spawn_key=(SHARD_STREAM, k))
                                              .generate_state(1, np.uint64)[0])))
            for k in range(config.shards)]
        self.actors: list[_ActorSlot] = []
        # A run that fails to start (a shard or actor that never answers) ends what it made: on a cluster it
        # joined, those would outlive it.
        try:
            self.replay = ShardedReplay(self.shards, batch_size=config.batch_size, prioritized=config.prioritized,
                                        rng=sampling_rng, timeout=config.remote_timeout, saved_shard=self._saved_shard)
            self.replay.start([shard_buffer(buffer) for buffer in checkpoint.buffers] if checkpoint is not None
                              else [None] * config.shards)
            actor_class = ray.remote(max_restarts=-1, max_task_retries=0)(RolloutActor)
            saved_states: list[dict[str, Any] | None] = rng_states.get("actors", [])
            states = [saved_states[i] if i < len(saved_states) else None for i in range(config.actors or 0)]
            self.actors = [_ActorSlot(cast(ActorHandle[RolloutActor], actor_class.options(
                name=f"{token}/actor{i}").remote(i, config, shard_names, state)), rng_states=state)
                for i, state in enumerate(states)]
            self.stats = UpdateStats()
            self._next_actor = 0
            self.learner = Learner(agent, self.replay, self.limiter, prefetch=config.learner_prefetch)
            self.learner.updates = counters.get("updates", 0)
            self._publish()
        except BaseException:
            if hasattr(self, "learner"):
                self.learner.close()
            self._kill_remote()
            if self.evaluation is not None:
                self.evaluation.close()
            raise

    # ---------------------------------------------------------------- the run

    def train(self, *, progress: bool | None, stop_after: int | None,
              on_episode: Callable[[dict[str, float]], None] | None) -> TrainResult:
        config = self.config
        self.display = RunProgress(config.episodes, None, progress_style(progress))
        self.on_episode = on_episode
        stop_at = config.episodes if stop_after is None else min(config.episodes, self.episodes_done + stop_after)
        first_episode = self.episodes_done
        try:
            while self.episodes_done < stop_at:
                self._launch()
                busy = self._learn()
                self._take_reports(stop_at, wait=0.0 if busy else _IDLE_WAIT)
            self._save_checkpoint()
        except KeyboardInterrupt:
            if self.episodes_done > first_episode:
                self._save_checkpoint()
            raise
        finally:
            self.display.close()
        self._warn_if_outrun()
        metrics = {"updates": float(self.learner.updates), "inserts": float(self.limiter.inserts),
                   "samples_per_insert": self.limiter.achieved(),
                   "target_samples_per_insert": self.limiter.samples_per_insert}
        return TrainResult(run_dir=self.folder.path, config=config, agent=self.agent,
                           episodes=self.folder.read_episodes(), metrics=metrics)

    def _warn_if_outrun(self) -> None:
        """Free actors on a fast simulator collect far more than the learner can use: say so, and what holds the
        ratio, rather than let a run that barely trained pass for a finished one."""
        achieved, target = self.limiter.achieved(), self.limiter.samples_per_insert
        if self.limiter.outrun():
            _log.warning("the actors outran the learner: %d updates for %d transitions, %.3g samples per inserted "
                         "transition against the target %g; on a fast simulator, a ratio_tolerance (the default, "
                         "without --free-actors) holds the target (docs/distributed.md)", self.learner.updates,
                         self.limiter.inserts, achieved, target)

    def stop(self) -> None:
        """End the learner's thread, and every actor and shard of the run (on a cluster it joined, they would
        outlive it otherwise)."""
        self.learner.close()
        self._kill_remote()
        if self.evaluation is not None:
            self.evaluation.close()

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
                in_flight = sum(len(s.in_flight) for s in self.actors) * chunk
                if not self.limiter.can_insert(chunk, in_flight):
                    return
                random_actions = self.total_steps + in_flight < self.config.random_steps
                slot.in_flight[slot.handle.rollout.remote(self.weights, random_actions)] = now
                self._next_actor = (index + 1) % count

    def _take_reports(self, stop_at: int, wait: float) -> None:
        """Book the rollout calls that have answered (waiting up to ``wait`` seconds for one)."""
        refs = [ref for slot in self.actors for ref in slot.in_flight]
        ready, _ = ray.wait(refs, num_returns=1, timeout=wait) if refs else ([], [])
        if ready:
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        now = time.monotonic()
        for index, slot in enumerate(self.actors):
            for ref in [ref for ref in slot.in_flight if ref in ready]:
                del slot.in_flight[ref]
                try:
                    report = ray.get(ref, timeout=self.config.remote_timeout)
                except RayError as error:
                    self._actor_failed(index, slot, error)
                    continue
                if slot.in_flight:  # the next call starts now
                    slot.in_flight[next(iter(slot.in_flight))] = now
                self._book(index, slot, report, stop_at)
            if slot.in_flight and now - min(slot.in_flight.values()) > self.config.remote_timeout:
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
        if not slot.failing:
            _log.warning("actor %d failed (%s); Ray restarts it and the run goes on", index,
                         str(error).strip().splitlines()[0][:160])
            slot.failing, slot.failed_incarnation = True, slot.incarnation
        slot.idle_until = time.monotonic() + _RETRY_AFTER

    def _book(self, index: int, slot: _ActorSlot, report: RolloutReport, stop_at: int) -> None:
        if slot.incarnation is not None and slot.incarnation != report.incarnation and not slot.failing:
            _log.warning("actor %d was restarted; the run goes on", index)
        if slot.failing and report.incarnation != slot.failed_incarnation:
            slot.failing = False  # the restarted actor answers: a later failure is another one
        slot.incarnation = report.incarnation
        slot.rng_states = report.rng_states
        self.total_steps += report.steps
        self.limiter.inserts += report.inserted
        for episode in report.episodes:
            if self.episodes_done >= stop_at:
                break  # its transitions are stored; the run has all the episodes it asked for
            record = episode_record(self.episodes_done + 1, episode.episode_return, episode.steps,
                                    self.total_steps, episode.wall_seconds, self.stats)
            record.update(actor=episode.actor, updates=self.learner.updates,
                          samples_per_insert=self.limiter.achieved())
            self.folder.append_episode(record)
            # Counted once written: an interrupt before this point (whose checkpoint counts episodes_done) must
            # not leave a checkpoint of more episodes than episodes.csv holds, which no resume could continue.
            self.episodes_done += 1
            self.stats = UpdateStats()
            self.display.show(record, self.folder.returns)
            if self.on_episode is not None:
                self.on_episode(record)
            if self.evaluation is not None and self.evaluation.due(
                    self.total_steps, ending=self.episodes_done == self.config.episodes):
                self.evaluation.run(self.agent.act, self.episodes_done, self.total_steps)
            if self.episodes_done % self.config.checkpoint_every == 0 and self.episodes_done < stop_at:
                self._save_checkpoint()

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

    def _save_checkpoint(self) -> None:
        # A shard that cannot be read now (down, or too slow) keeps what the last checkpoint held of it.
        with self.learner.lock:  # the prefetching thread draws nothing meanwhile
            snapshots = self.replay.snapshots()
            rng_states = {"learner": self.replay.rng.bit_generator.state,
                          "actors": [slot.rng_states for slot in self.actors]}
        buffers = [buffer if buffer is not None else self._saved_shard(k) for k, buffer in enumerate(snapshots)]
        counters = {"updates": self.learner.updates, "samples": self.limiter.samples, "inserts": self.limiter.inserts}
        self.last_checkpoint = write_checkpoint(
            self.folder.checkpoints, config=self.config, episodes_done=self.episodes_done, total_steps=self.total_steps,
            agent_state=self.agent.state_dict(), buffer=[buffer if buffer is not None else self._empty_shard(k)
                                                         for k, buffer in enumerate(buffers)],
            rng_states=rng_states, keep=self.config.keep_checkpoints, counters=counters)

    def _saved_shard(self, k: int) -> Buffer | None:
        """Shard k's buffer in the run's last checkpoint (None before the first)."""
        return None if self.last_checkpoint is None else shard_buffer(load_buffer(self.last_checkpoint / shard_file(k)))

    def _empty_shard(self, k: int) -> Buffer:
        return shard_buffer(make_buffer(self.config, self.obs_dim, self.act_dim, seed=k,
                                        capacity=shard_capacity(self.config, k)))
