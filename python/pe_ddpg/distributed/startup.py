"""Start-up: wait for the run's shards and actors, telling one Ray cannot place from one that is placed and starting.

A Ray actor is placed on a node that has a free CPU (each of ours takes one to be placed), then its worker process
starts (on a busy node at Ray's nice 15 that can take minutes: importing torch, making the environment) and runs
its constructor. Ray's actor table (``ray._private.state``: Ray has no public API for it without the dashboard)
tells the two apart: a placed actor has a worker process. So the wait, up to ``startup_timeout``:

- says every 15 s what it waits for, each with its state (not placed, with how many CPUs the cluster has free;
  or starting on a node, for how long);
- gives up at once for an actor no node could ever hold (the cluster has no CPU at all);
- at the limit, raises RunError naming what was not placed (free CPUs, or lower actors) and what was still
  starting (raise ``startup_timeout``), separately from ``remote_timeout``, which bounds calls once started.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import ray
from ray.actor import ActorHandle
from ray.exceptions import RayError

from ..errors import RunError

__all__ = ["StartError", "Starting", "wait_until_started"]

_log = logging.getLogger("pe_ddpg")
_REPORT_EVERY = 15.0
_POLL = 1.0


@dataclass(frozen=True)
class Starting:
    """One thing the run waits for: the actor that does it and the call that answers once it has started."""

    handle: ActorHandle[Any]
    ref: ray.ObjectRef[Any]


class StartError(Exception):
    """The call of ``name`` raised ``error`` (a Ray error: its constructor failed, its process died)."""

    def __init__(self, name: str, error: RayError) -> None:
        super().__init__(f"{name} did not start: {error}")
        self.name = name
        self.error = error


def wait_until_started(waiting: Mapping[str, Starting], limit: float) -> dict[str, Any]:
    """Each call's answer, once all have answered, within ``limit`` seconds (StartError for a call that raised)."""
    started = time.monotonic()
    reported = started
    placed_at: dict[str, float] = {}
    answered: dict[str, Any] = {}
    while True:
        left = {name: item for name, item in waiting.items() if name not in answered}
        if not left:
            return answered
        ready, _ = ray.wait([item.ref for item in left.values()], num_returns=len(left), timeout=_POLL)
        for name, item in left.items():
            if item.ref in ready:
                try:
                    answered[name] = ray.get(item.ref, timeout=0)
                except RayError as error:
                    raise StartError(name, error) from None
        left = {name: item for name, item in left.items() if name not in answered}
        if not left:
            return answered
        now = time.monotonic()
        states = {name: _placed(item.handle) for name, item in left.items()}
        for name, placed in states.items():
            if placed is not None:
                placed_at.setdefault(name, now)
        if ray.cluster_resources().get("CPU", 0.0) < 1.0:
            raise RunError(f"{_names(left)} cannot be placed: the Ray cluster has no CPU, and each actor and "
                              "replay shard of a run needs one to be placed")
        if now - started > limit:
            raise RunError(_verdict(states, placed_at, now, limit))
        if now - reported >= _REPORT_EVERY:
            reported = now
            _log.warning("waiting for %d of %d to start (startup_timeout %g s): %s", len(left), len(waiting), limit,
                         "; ".join(_state(name, placed, placed_at, now) for name, placed in states.items()))


def _placed(handle: ActorHandle[Any]) -> str | None:
    """The node an actor was placed on, once it has a worker process (None before, or where Ray does not say)."""
    try:
        from ray._private.state import state

        info = state.actor_table(handle._actor_id.hex())
    except Exception:  # a private API: without it, every actor reads as not yet placed
        return None
    if not info or not info.get("Pid") or not info.get("Address", {}).get("Port"):
        return None
    return str(info["Address"].get("NodeID", ""))


def _free_cpus() -> str:
    free, total = ray.available_resources().get("CPU", 0.0), ray.cluster_resources().get("CPU", 0.0)
    return f"{free:g} of the cluster's {total:g} CPUs are free"


def _state(name: str, node: str | None, placed_at: dict[str, float], now: float) -> str:
    if node is None:
        return f"{name} not placed yet ({_free_cpus()})"
    return f"{name} starting on node {node[:8]} for {now - placed_at[name]:.0f} s"


def _names(items: Mapping[str, Any]) -> str:
    names = list(items)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"


def _verdict(states: dict[str, str | None], placed_at: dict[str, float], now: float, limit: float) -> str:
    unplaced = {name: node for name, node in states.items() if node is None}
    starting = {name: node for name, node in states.items() if node is not None}
    parts = []
    if unplaced:
        parts.append(f"{_names(unplaced)} could not be placed: Ray found no node for them ({_free_cpus()}; other "
                     "jobs may hold the rest); free CPUs, add nodes or run fewer --actors")
    if starting:
        longest = max(now - placed_at[name] for name in starting)
        parts.append(f"{_names(starting)} {'was' if len(starting) == 1 else 'were'} placed and still starting "
                     f"after {longest:.0f} s (a busy node: Ray's workers run at nice 15 on a cluster of `ray start`, "
                     "docs/guide/distributed.md); raise startup_timeout (--set startup_timeout=SECONDS)")
    return f"the run did not start within {limit:g} s (startup_timeout): " + "; ".join(parts)
