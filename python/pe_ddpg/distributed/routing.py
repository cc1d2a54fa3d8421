"""Inserts: the driver hands each actor's chunk to a shard, and accounts for every transition inserted.

An actor returns its chunk with its report; the driver passes the chunk's
reference to the next serving shard in turn (``ReplayShard.insert``) and books
the shard's answer. The data goes from the actor to the shard (Ray inlines a
small chunk in the replies instead, through the driver); what the driver gains
is that it hears of every insert, from the shard that took it. That is what
makes the ledger exact where actors that insert themselves would not: an actor
that dies between its insert and its report would leave transitions in a shard
that no one had counted.

A chunk whose insert fails (its shard died) goes to the next serving shard; one
that no shard can take now waits at the driver. A shard that raises on a chunk
ends the run with that error: any other shard would raise too. An insert that takes longer
than ``remote_timeout`` is counted as timed out and is still waited for (a late
answer still counts), since sending the chunk elsewhere could store it twice.

The ledger: every transition inserted is stored in a shard now, was overwritten
there (the oldest go when a shard is full), or was lost with a shard that died,
in what it had taken since the checkpoint it came back from. Each is counted
on its own: inserted from the shards' answers to the driver, stored and
overwritten from the shards' own counts, lost from the lineage of each shard's
incarnations, so that ``inserted == stored + overwritten + lost`` is a check,
not a definition (bench/soak.py and the tests assert it).
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import ray
from ray.actor import ActorHandle
from ray.exceptions import GetTimeoutError, ObjectLostError, RayError, RayTaskError

from .shard import Chunk, ReplayShard, ShardStatus

__all__ = ["Accounts", "ChunkRouter", "RemoteCalls", "TransitionLedger"]

_log = logging.getLogger("pe_ddpg")


class RemoteCalls:
    """Remote calls of the run that timed out, failed, or were sent again, counted by kind (thread-safe: the learner's
    thread counts its own)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: collections.Counter[str] = collections.Counter()

    def count(self, outcome: str, kind: str, number: int = 1) -> None:
        """Count ``number`` calls of ``kind`` (rollout, insert, sample, ...) with ``outcome`` (timed_out, failed,
        retried)."""
        with self._lock:
            self.counts[f"{kind}_{outcome}"] += number

    def total(self, outcome: str) -> int:
        with self._lock:
            return sum(count for key, count in self.counts.items() if key.endswith(f"_{outcome}"))


@dataclass
class _Incarnation:
    """What the driver knows of one incarnation of a shard."""

    restored: int | None = None
    """The ``added`` count of the buffer it started from (None until it has started)."""
    acknowledged: int = 0
    """Transitions it answered an insert for."""


@dataclass(frozen=True)
class Accounts:
    """Where the transitions inserted went, each counted on its own (see the module docstring)."""

    inserted: int
    stored: int
    overwritten: int
    lost: int

    @property
    def balanced(self) -> bool:
        return self.inserted == self.stored + self.overwritten + self.lost


@dataclass
class TransitionLedger:
    """Each shard's incarnations in the order they served, with what each started from and took.

    The lost transitions of an incarnation that died are those it had taken beyond what its successor started
    from: restored + acknowledged - the successor's restored.
    """

    shards: int
    inserted: int = 0
    """Transitions acknowledged by a shard since the run began (a resumed run starts from its checkpoint's)."""
    lost_before: int = 0
    """Transitions lost before this process took over (a resumed run's checkpoint's)."""
    _lineages: list[dict[str, _Incarnation]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self._lineages = [{} for _ in range(self.shards)]

    def acknowledged(self, shard: int, incarnation: str, count: int) -> None:
        with self._lock:
            self.inserted += count
            self._lineages[shard].setdefault(incarnation, _Incarnation()).acknowledged += count

    def started(self, shard: int, incarnation: str, restored: int) -> int:
        """Incarnation ``incarnation`` of ``shard`` started from a buffer of ``restored`` added transitions: how
        many its predecessor took that are lost (0 for the first)."""
        with self._lock:
            lineage = self._lineages[shard]
            before = self._lost(shard)
            lineage.setdefault(incarnation, _Incarnation()).restored = restored
            # dicts keep insertion order: a new incarnation acknowledged before it started is moved last
            lineage[incarnation] = lineage.pop(incarnation)
            return self._lost(shard) - before

    def lost(self) -> int:
        with self._lock:
            return self.lost_before + sum(self._lost(k) for k in range(self.shards))

    def _lost(self, shard: int) -> int:
        started = [(incarnation.restored, incarnation.acknowledged) for incarnation in self._lineages[shard].values()
                   if incarnation.restored is not None]
        return sum(restored + acknowledged - successor for (restored, acknowledged), (successor, _) in
                   itertools.pairwise(started))

    def accounts(self, statuses: Sequence[ShardStatus]) -> Accounts:
        """The books against the shards' own counts (``statuses``: every shard's, from its current incarnation)."""
        return Accounts(self.inserted, sum(status.size for status in statuses),
                        sum(status.added - status.size for status in statuses), self.lost())


@dataclass
class _Insert:
    chunk: ray.ObjectRef[Chunk | None]
    transitions: int
    shard: int = -1
    sent_at: float = 0.0
    timed_out: bool = False


class ChunkRouter:
    """Sends the actors' chunks to the serving shards in turn, books their answers, sends again what failed."""

    def __init__(self, handles: Sequence[ActorHandle[ReplayShard]], ledger: TransitionLedger, calls: RemoteCalls, *,
                 serving: Callable[[], list[int]], timeout: float) -> None:
        self.handles = list(handles)
        self.ledger = ledger
        self.calls = calls
        self.serving = serving
        self.timeout = timeout
        self.lost_in_transit = 0
        """Transitions whose chunk was lost before a shard took it (its actor's node died with it)."""
        self._waiting: collections.deque[_Insert] = collections.deque()
        self._in_flight: dict[ray.ObjectRef[ShardStatus], _Insert] = {}
        self._next = 0

    @property
    def pending(self) -> int:
        """Transitions handed to the router and not yet acknowledged (waiting or in flight)."""
        return sum(insert.transitions for insert in self._waiting) + sum(
            insert.transitions for insert in self._in_flight.values())

    def send(self, chunk: ray.ObjectRef[Chunk | None], transitions: int) -> None:
        """Insert ``chunk`` (an actor's second return value) into the next serving shard."""
        self._waiting.append(_Insert(chunk, transitions))
        self._dispatch()

    def poll(self, wait: float = 0.0) -> None:
        """Book the inserts that have answered (waiting up to ``wait`` seconds for all of them) in the ledger."""
        if self._in_flight:
            refs = list(self._in_flight)
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=wait)
            for ref in ready:
                self._book(ref, self._in_flight.pop(ref))
            now = time.monotonic()
            for insert in self._in_flight.values():
                if not insert.timed_out and now - insert.sent_at > self.timeout:
                    insert.timed_out = True
                    self.calls.count("timed_out", "insert")
                    _log.warning("replay shard %d gave no answer to an insert within %g s (remote_timeout); the "
                                 "driver waits on for it", insert.shard, self.timeout)
        self._dispatch()

    def settle(self, timeout: float) -> None:
        """Send what waits and wait (up to ``timeout`` seconds) until every insert has answered, as before a
        checkpoint."""
        deadline = time.monotonic() + timeout
        self.poll()
        while (self._in_flight or self._waiting) and time.monotonic() < deadline:
            self.poll(wait=min(0.05, max(deadline - time.monotonic(), 0.0)))
            if self._waiting and not self.serving():
                break  # no shard serves: what waits stays for later

    def _dispatch(self) -> None:
        serving = self.serving()
        while self._waiting and serving:
            insert = self._waiting.popleft()
            insert.shard = serving[self._next % len(serving)]
            self._next += 1
            insert.sent_at, insert.timed_out = time.monotonic(), False
            self._in_flight[self.handles[insert.shard].insert.remote(insert.chunk)] = insert

    def _book(self, ref: ray.ObjectRef[ShardStatus], insert: _Insert) -> None:
        try:
            status = ray.get(ref, timeout=self.timeout)
        except ObjectLostError:  # the chunk itself: the shard never took it, and no other can
            self.calls.count("failed", "insert")
            self.lost_in_transit += insert.transitions
            return
        except RayTaskError as error:  # the shard refused the chunk: another would too, so the run ends with it
            raise error.as_instanceof_cause() from None  # type: ignore[no-untyped-call]
        except (GetTimeoutError, RayError):
            self.calls.count("failed", "insert")
            self.calls.count("retried", "insert")
            self._waiting.append(insert)  # to the next serving shard
            return
        self.ledger.acknowledged(insert.shard, status.incarnation, insert.transitions)

