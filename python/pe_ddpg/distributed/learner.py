"""The learner: the single-process Agent, fed by exact prioritized sampling over all replay shards, with prefetching.

Exact global prioritization. One buffer of N transitions draws a batch of B by
cutting [0, T) into B equal strata and drawing one target in each. Over K
shards with totals T_1 .. T_K the learner does the same over their
concatenation [0, T_1 + ... + T_K): a target t with C_(k-1) <= t < C_k (C_k =
T_1 + ... + T_k) goes to shard k as the position (t - C_(k-1)) / T_k, which the
shard's engine turns back into its own target (``sample_at``). The union is
then distributed exactly as a batch from one buffer holding every shard's
transitions. Its importance weights (N P(i))^-beta / max_j (N P(j))^-beta =
(p_min / p_i)^beta need only the global minimum priority, the least of the
shards' minima: the shards return each sampled transition's priority and the
learner weighs them all itself. (RLlib's Ape-X draws each batch from a single
shard, prioritized within that shard only.) A uniform (DDPG) replay does the
same with i.i.d. targets and the shards' sizes as totals.

The totals are those the shards reported with their last answer. When chunks
are inserted in between, a shard scales its positions by its current total, so the
batch is distributed as one from the shards' contents a moment apart.

Prefetching: the request for the next batch goes out before the update on this
one, so the remote hop hides behind the gradient step. The priorities an
update computes go back with the next request to the same shards, with the
batch's generations (slots overwritten since are left alone) and the shard's
incarnation (a restarted shard ignores priorities meant for its predecessor).

A shard that fails (an error, or no answer within remote_timeout) is marked
down, said so on the ``pe_ddpg`` logger, and left out while the others serve.
It is asked now and then whether it answers again: a slow shard comes back as
it was; one that Ray restarted (a new incarnation) is given its buffer from the
run's last checkpoint (or comes back empty when there is none yet), and the
run's ledger (:mod:`.routing`) counts what it had taken since as lost.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import ray
from ray.actor import ActorHandle
from ray.exceptions import GetTimeoutError, RayError, RayTaskError

from ..agent import Agent, UpdateResult
from ..errors import RunError
from .rate_limiter import SampleToInsertRatio
from .routing import RemoteCalls, TransitionLedger
from .shard import TRANSITION_FIELDS, PriorityUpdate, ReplayShard, SavedShard, ShardBatch, ShardStatus, Transitions
from .startup import StartError, Starting, wait_until_started

__all__ = ["Learner", "SampledBatch", "ShardedReplay", "importance_weights", "split_positions"]

_log = logging.getLogger("pe_ddpg")
# Below 1: a position rounded up to 1.0 would leave its shard.
_BELOW_ONE = float(np.nextafter(1.0, 0.0))
# Seconds between attempts to reach a shard that is down.
_PROBE_INTERVAL = 1.0
# Seconds a learner step waits for a batch before it lets the driver do other work.
_IDLE_SECONDS = 0.005


def split_positions(totals: Sequence[float], targets: np.ndarray) -> list[np.ndarray]:
    """Each shard's positions in [0, 1) for sorted targets in [0, sum(totals)) over the shards laid end to end.

    A target at or past the sum (rounding) goes to the last shard with a positive total; none goes to a shard
    whose total is zero.
    """
    masses = np.asarray(totals, dtype=np.float64)
    ends = np.cumsum(masses)
    starts = np.concatenate(([0.0], ends[:-1]))
    last = int(np.flatnonzero(masses > 0.0)[-1])
    shard_of = np.minimum(np.searchsorted(ends, targets, side="right"), last)
    return [np.clip((targets[shard_of == k] - starts[k]) / masses[k], 0.0, _BELOW_ONE) if masses[k] > 0.0
            else np.empty(0) for k in range(len(masses))]


def importance_weights(priorities: np.ndarray, min_priority: float, beta: float) -> np.ndarray:
    """(p_min / p_i) ** beta as float32, computed as the engine does for one buffer (double, rounded once)."""
    if beta == 0.0:
        return np.ones(len(priorities), dtype=np.float32)
    if beta == 1.0:
        return np.asarray(min_priority / priorities, dtype=np.float32)
    return np.asarray(np.exp(beta * (np.log(min_priority) - np.log(priorities))), dtype=np.float32)


@dataclass(frozen=True)
class SampledBatch(Transitions):
    """A batch drawn from several shards, in shard order; what Agent.update reads, and where each row came from."""

    weights: np.ndarray
    indices: np.ndarray
    generations: np.ndarray
    parts: list[tuple[int, str, slice]]
    """(shard, its incarnation, the rows it gave) for each shard that gave rows."""


@dataclass(frozen=True)
class _Request:
    refs: dict[int, ray.ObjectRef[ShardBatch]]
    counts: dict[int, list[int]]
    """Each shard's rows of each batch asked for, in order."""


class ShardedReplay:
    """The learner's view of the replay shards: sampling over all of them, priority updates back, failures.

    ledger and calls: the run's, where restarts and failed calls are counted (fresh ones by default).
    """

    def __init__(self, handles: Sequence[ActorHandle[ReplayShard]], *, batch_size: int, prioritized: bool,
                 rng: np.random.Generator, timeout: float, saved_shard: Callable[[int], SavedShard | None],
                 ledger: TransitionLedger | None = None, calls: RemoteCalls | None = None) -> None:
        self.handles = list(handles)
        self.batch_size = batch_size
        self.prioritized = prioritized
        self.rng = rng
        self.timeout = timeout
        self.saved_shard = saved_shard
        count = len(self.handles)
        self.ledger = ledger if ledger is not None else TransitionLedger(count)
        self.calls = calls if calls is not None else RemoteCalls()
        self.status: list[ShardStatus | None] = [None] * count
        self.up = [False] * count
        # Filled by the learner's updates, emptied by its prefetching thread: deques take both at once.
        self._updates: list[collections.deque[PriorityUpdate]] = [collections.deque() for _ in range(count)]
        self._probes: dict[int, ray.ObjectRef[ShardStatus]] = {}
        self._next_probe: dict[int, float] = {}
        self._starting: dict[int, ray.ObjectRef[ShardStatus]] = {}
        self._refreshing: dict[int, ray.ObjectRef[ShardStatus]] = {}

    def start(self, saved: Sequence[SavedShard | None], limit: float | None = None) -> None:
        """Give every shard its buffer (a checkpoint's, or None for empty) and wait until all serve, up to ``limit``
        seconds (default: the timeout) for them to be placed and started (:mod:`.startup`)."""
        waiting = {f"replay shard {k}": Starting(handle, handle.start.remote(buffer))
                   for k, (handle, buffer) in enumerate(zip(self.handles, saved, strict=True))}
        try:
            answers = wait_until_started(waiting, self.timeout if limit is None else limit)
        except StartError as failed:
            raise RunError(f"{failed.name} did not start: {_reason(failed.error)}") from None
        for index in range(len(self.handles)):
            status = self.status[index] = answers[f"replay shard {index}"]
            self.ledger.started(index, status.incarnation, status.restored)
            self.up[index] = True

    def serving(self) -> list[int]:
        """The shards that serve now."""
        return [k for k, up in enumerate(self.up) if up]

    @property
    def size(self) -> int:
        """Transitions in the shards that serve, as they last reported."""
        return sum(status.size for status, up in zip(self.status, self.up, strict=True) if up and status)

    def request(self, batches: int = 1) -> _Request | None:
        """Ask every serving shard for its part of the next ``batches`` batches, each drawn over all shards (and
        give it its priority updates); None while no serving shard holds a transition."""
        serving = [k for k, up in enumerate(self.up) if up]
        totals = [self._status(k).total for k in serving]
        if not serving or sum(totals) <= 0.0:
            self._refresh(serving)
            return None
        total = sum(totals)
        parts: list[list[np.ndarray]] = [[] for _ in serving]
        for _ in range(batches):
            if self.prioritized:
                targets = (np.arange(self.batch_size) + self.rng.random(self.batch_size)) * (total / self.batch_size)
            else:
                targets = np.sort(self.rng.random(self.batch_size) * total)
            for mine, positions in zip(parts, split_positions(totals, targets), strict=True):
                mine.append(positions)
        refs = {k: self.handles[k].sample.remote(np.concatenate(mine), self._take_updates(k))
                for k, mine in zip(serving, parts, strict=True)}
        counts = {k: [len(positions) for positions in mine] for k, mine in zip(serving, parts, strict=True)}
        return _Request(refs, counts)

    def collect(self, request: _Request, beta: float) -> list[SampledBatch] | None:
        """The batches asked for, weighted for ``beta``; None when a shard failed (it is marked down: ask again)."""
        answers = self._answers(request.refs)
        if answers is None:
            return None
        minimum = min(answer.status.min_stored_priority for answer in answers.values())
        starts = {k: np.concatenate(([0], np.cumsum(counts))) for k, counts in request.counts.items()}
        return [self._batch(answers, {k: slice(int(at[b]), int(at[b + 1])) for k, at in starts.items()}, minimum, beta)
                for b in range(len(next(iter(request.counts.values()))))]

    def _batch(self, answers: dict[int, ShardBatch], rows: dict[int, slice], minimum: float,
               beta: float) -> SampledBatch:
        """One batch: each shard's rows of it, in shard order."""
        parts, start = [], 0
        for k, answer in answers.items():
            count = rows[k].stop - rows[k].start
            parts.append((k, answer.status.incarnation, slice(start, start + count)))
            start += count

        def joined(name: str) -> np.ndarray:
            return np.concatenate([getattr(answer, name)[rows[k]] for k, answer in answers.items()])

        weights = (importance_weights(joined("priorities"), minimum, beta) if self.prioritized
                   else np.ones(self.batch_size, dtype=np.float32))
        return SampledBatch(**{name: joined(name) for name in TRANSITION_FIELDS}, weights=weights,
                            indices=joined("indices"), generations=joined("generations"), parts=parts)

    def _answers(self, refs: dict[int, ray.ObjectRef[ShardBatch]]) -> dict[int, ShardBatch] | None:
        """Every shard's answer, or None after marking those that failed down."""
        try:  # one call for all: what a learner step costs the driver is mostly Ray's per-call overhead
            answers = dict(zip(refs, ray.get(list(refs.values()), timeout=self.timeout), strict=True))
        except RayError as error:
            ready, _ = ray.wait(list(refs.values()), num_returns=len(refs), timeout=0)
            for k, ref in refs.items():
                if ref not in ready:
                    if isinstance(error, GetTimeoutError):
                        self.calls.count("timed_out", "sample")
                        self._down(k, f"no answer within {self.timeout:g} s")
                    continue
                try:
                    ray.get(ref, timeout=0)
                except RayError as error:
                    self.calls.count("failed", "sample")
                    self._down(k, _reason(error))
            return None
        for k, answer in answers.items():
            if answer.status.incarnation != self._status(k).incarnation:
                self._down(k, "it was restarted")
                return None
            self.status[k] = answer.status
        return answers

    def give_priorities(self, batch: SampledBatch, td_errors: np.ndarray) -> None:
        """Keep the batch's new priorities for each shard it came from, to go with the next request there."""
        for k, incarnation, rows in batch.parts:
            self._updates[k].append(PriorityUpdate(incarnation, batch.indices[rows], td_errors[rows],
                                                   batch.generations[rows]))

    def check(self) -> None:
        """Look, without waiting, whether shards that are down answer again, and restore those that restarted."""
        now = time.monotonic()
        for k in [k for k, up in enumerate(self.up) if not up and k not in self._probes and k not in self._starting]:
            if now >= self._next_probe.get(k, 0.0):
                self._probes[k] = self.handles[k].status.remote()
        for k, ref in list(self._probes.items()):
            if not ray.wait([ref], timeout=0)[0]:
                continue
            del self._probes[k]
            try:
                status: ShardStatus = ray.get(ref, timeout=self.timeout)
            except RayError:
                self.calls.count("failed", "probe")
                self._next_probe[k] = now + _PROBE_INTERVAL
                continue
            if status.started:
                self._back(k, status, "answers again")
            else:
                saved = self.saved_shard(k)
                _log.warning("replay shard %d was restarted; it comes back %s", k,
                             "empty (no checkpoint yet)" if saved is None
                             else f"with its {len(saved.buffer)} transitions of the last checkpoint")
                self._starting[k] = self.handles[k].start.remote(saved)
        for k, ref in list(self._starting.items()):
            if not ray.wait([ref], timeout=0)[0]:
                continue
            del self._starting[k]
            try:
                status = ray.get(ref, timeout=self.timeout)
            except RayError:
                self.calls.count("failed", "restore")
                self._next_probe[k] = now + _PROBE_INTERVAL
                continue
            lost = self.ledger.started(k, status.incarnation, status.restored)
            self._back(k, status, "is back", f"; the {lost} it had taken since that checkpoint are lost")

    def recover(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds until every shard serves, restoring those that restarted as :meth:`check`
        does, those restarted unseen (Ray brought them back between two calls) included.

        For the end of a run: a shard killed shortly before it would otherwise go into the last checkpoint as its
        previous checkpoint's copy, and the run's books could not be read."""
        deadline = time.monotonic() + timeout
        for k, status in enumerate(self.statuses()):
            if not self.up[k]:
                continue
            if status is None:
                self._down(k, f"no answer within {self.timeout:g} s")
            elif status.incarnation != self._status(k).incarnation:
                self._down(k, "it was restarted")
        while True:
            self.check()
            if all(self.up) or time.monotonic() >= deadline:
                return
            time.sleep(_PROBE_INTERVAL / 10)

    def snapshots(self) -> list[SavedShard | None]:
        """Every serving shard's buffer (None for shards that are down or do not answer in time)."""
        refs = {k: handle.snapshot.remote() for k, handle in enumerate(self.handles) if self.up[k]}
        ready, _ = ray.wait(list(refs.values()), num_returns=len(refs), timeout=self.timeout)
        buffers: list[SavedShard | None] = [None] * len(self.handles)
        for k, ref in refs.items():
            if ref in ready:
                try:
                    buffers[k] = ray.get(ref, timeout=self.timeout)
                except RayError as error:
                    self.calls.count("failed", "snapshot")
                    self._down(k, _reason(error))
            else:
                self.calls.count("timed_out", "snapshot")
                self._down(k, f"no answer within {self.timeout:g} s")
        return buffers

    def statuses(self) -> list[ShardStatus | None]:
        """Every shard's status now (None for one that does not answer in time)."""
        refs = [handle.status.remote() for handle in self.handles]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=self.timeout)
        found: list[ShardStatus | None] = []
        for ref in refs:
            try:
                found.append(ray.get(ref, timeout=0) if ref in ready else None)
            except RayError:
                found.append(None)
        return found

    def _refresh(self, serving: list[int]) -> None:
        """Ask serving shards how full they are, without waiting: while none held data, no batch asked them."""
        for k in serving:
            ref = self._refreshing.get(k)
            if ref is None:
                self._refreshing[k] = self.handles[k].status.remote()
            elif ray.wait([ref], timeout=0)[0]:
                del self._refreshing[k]
                try:
                    status: ShardStatus = ray.get(ref, timeout=self.timeout)
                except RayError as error:
                    self.calls.count("failed", "status")
                    self._down(k, _reason(error))
                    continue
                if status.incarnation == self._status(k).incarnation:
                    self.status[k] = status
                else:
                    self._down(k, "it was restarted")

    def _status(self, k: int) -> ShardStatus:
        status = self.status[k]
        assert status is not None, "a serving shard has reported"
        return status

    def _take_updates(self, k: int) -> PriorityUpdate | None:
        current = self._status(k).incarnation
        updates = []
        while self._updates[k]:
            update = self._updates[k].popleft()
            if update.incarnation == current:
                updates.append(update)
        if not updates:
            return None
        return PriorityUpdate(current, *(np.concatenate([getattr(update, name) for update in updates])
                                         for name in ("indices", "td_errors", "generations")))

    def _down(self, k: int, reason: str) -> None:
        if self.up[k]:
            _log.warning("replay shard %d is down (%s); sampling from the other shards until it is back", k, reason)
        self.up[k] = False
        self._updates[k].clear()

    def _back(self, k: int, status: ShardStatus, how: str, more: str = "") -> None:
        self.status[k] = status
        self.up[k] = True
        _log.warning("replay shard %d %s, with %d transitions%s", k, how, status.size, more)


class Learner:
    """Updates the Agent on batches from the shards, one step at a time.

    With ``prefetch`` = k >= 1 a thread draws the batches, k at a time (one call per shard for all k), and keeps
    them ready: while an update runs on one batch, the thread asks the shards for the next ones and waits for
    them, so the hop and what Ray's calls cost the driver (bench/results/distributed.md) overlap the gradient
    step instead of adding to it (torch computes without holding the GIL). With 0 each step asks, waits, then
    updates.
    """

    def __init__(self, agent: Agent, replay: ShardedReplay, limiter: SampleToInsertRatio, *,
                 prefetch: int) -> None:
        if prefetch < 0:
            raise ValueError(f"prefetch must be >= 0, got {prefetch}")
        self.agent = agent
        self.replay = replay
        self.limiter = limiter
        self.updates = 0
        self.beta = 0.0
        """The importance-sampling exponent the next batches are weighted with (the driver sets it)."""
        # The thread and the driver both use the replay: snapshots for checkpoints take this lock too.
        self.lock = threading.Lock()
        self._per_request = max(prefetch, 1)
        self._ready: queue.Queue[SampledBatch | BaseException] = queue.Queue()
        # Batches drawn or being drawn whose samples the limiter does not count yet, and its own lock, held only
        # to change the counts (the lock above is held across a draw's remote calls, which a step must not wait
        # for): counting them from the queue instead let the thread draw one too many between a step's get and
        # its count.
        self._uncounted = 0
        self._counting = threading.Lock()
        self._taken = threading.Event()  # a step took a batch: the thread may draw again
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if prefetch:
            self._thread = threading.Thread(target=self._prefetch, name="pe_ddpg-prefetch", daemon=True)
            self._thread.start()

    def step(self, beta: float) -> UpdateResult | None:
        """One update if the rate limiter and the shards allow it (None otherwise, after a few milliseconds at
        most, or a shard's timeout)."""
        self.beta = beta
        if self._thread is None:
            with self.lock:
                for batch in self._draw():
                    self._ready.put(batch)
        try:
            found = self._ready.get(timeout=_IDLE_SECONDS if self._thread is not None else 0.0)
        except queue.Empty:
            return None
        if isinstance(found, BaseException):
            raise found
        with self._counting:
            self.limiter.samples += len(found)
            self._uncounted -= 1
        self._taken.set()
        update = self.agent.update(found)
        self.replay.give_priorities(found, update.td_errors)
        self.updates += 1
        return update

    def close(self) -> None:
        """Stop the prefetching thread (batches it drew and no step took are dropped, uncounted)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.replay.timeout + 1.0)

    def _draw(self) -> list[SampledBatch]:
        """Batches (called with the lock held): as many, up to the prefetch, as the rate limiter allows beyond
        those drawn and not yet counted, if the shards can give them; none otherwise."""
        self.replay.check()
        batch_size = self.replay.batch_size
        with self._counting:  # reserved before the remote calls, so that a step's count never meets a stale one
            count = self.limiter.batches_allowed(batch_size, self._uncounted * batch_size, most=self._per_request)
            self._uncounted += count
        batches: list[SampledBatch] = []
        try:
            request = self.replay.request(count) if count else None
            batches = (self.replay.collect(request, self.beta) or []) if request is not None else []
        finally:
            with self._counting:
                self._uncounted -= count - len(batches)
        return batches

    def _prefetch(self) -> None:
        try:
            while not self._stop.is_set():
                if self._ready.qsize() >= self._per_request:
                    self._taken.wait(timeout=_IDLE_SECONDS)
                    self._taken.clear()
                    continue
                with self.lock:
                    batches = self._draw()
                for batch in batches:
                    self._ready.put(batch)
                if not batches:
                    self._stop.wait(_IDLE_SECONDS)
        except BaseException as error:  # handed to the driver, which raises it
            self._ready.put(error)


def _reason(error: RayError) -> str:
    """The exception's name and the first sentence of its message's last line (a Ray error's first lines are a
    traceback)."""
    cause = error.cause if isinstance(error, RayTaskError) and error.cause is not None else error
    lines = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {lines[-1].split('. ')[0] if lines else ''}"
