"""Ape-X PE-DDPG on Ray: many rollout actors, sharded prioritized replay, one learner (docs/guide/distributed.md).

- :mod:`.actor`: a rollout actor (its environment, exploration noise and copy of the networks);
- :mod:`.shard`: a replay shard (one of the engine's buffers);
- :mod:`.learner`: exact prioritized sampling over all shards, prefetching, priority updates;
- :mod:`.rate_limiter`: samples per inserted transition, as Reverb's SampleToInsertRatio;
- :mod:`.routing`: the driver's inserts of the actors' chunks, and the ledger of every transition;
- :mod:`.startup`: waiting for actors and shards to be placed and started;
- :mod:`.run`: the driver that ``pe_ddpg.train`` hands a config with ``actors`` to;
- :mod:`.local_cluster`: a cluster of several Ray nodes on one machine, to see what a run survives.

Ray is an optional dependency (``pip install 'pe-ddpg[ray]'``): importing this
package does not need it, :func:`import_ray` says what is missing.
"""

from __future__ import annotations

import os
import signal
import threading
from types import ModuleType
from typing import Any

from ..config import ConfigError

__all__ = ["import_ray", "init_ray"]

# Read by Ray when it is imported, or by the processes of a cluster it starts (a
# cluster the run joins keeps its own settings); set here, on importing this
# package, because every module of it that imports Ray is imported after this.
# A local cluster then listens on 127.0.0.1 only and reports no usage
# statistics, and its workers run at the driver's niceness instead of Ray's 15:
# otherwise, on a machine with fewer cores than processes, the learner starves
# the actors of a plant that cannot wait (docs/guide/distributed.md gives the rates).
for _name, _value in (("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0"), ("RAY_USAGE_STATS_ENABLED", "0"),
                      ("RAY_worker_niceness", "0")):
    os.environ.setdefault(_name, _value)


def import_ray(needed_by: str = "actors") -> ModuleType:
    """Ray (with the settings above); ConfigError naming the extra when it is missing.

    needed_by: the setting or option that needs Ray, for the message.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError(f"{needed_by} needs Ray, an optional dependency: pip install 'pe-ddpg[ray]'") from None
    return ray


def init_ray(ray: ModuleType, **options: Any) -> None:
    """``ray.init(**options)``, keeping the SIGTERM handler the caller set.

    Ray replaces it with its own, which raises SystemExit: the run's ``finally`` clauses stop Ray's processes,
    but no checkpoint is written. The ``pe-ddpg`` command's handler makes SIGTERM end a run as Ctrl-C does (a
    distributed run saves its checkpoint, a study terminates its workers), so it is put back; a SIGTERM that
    comes while Ray starts, under Ray's handler, is handed to it after Ray is shut down. Without a handler of the
    caller's, Ray's stays.
    """
    callers_handler = signal.getsignal(signal.SIGTERM)
    if not callable(callers_handler) or threading.current_thread() is not threading.main_thread():
        ray.init(**options)
        return
    try:
        ray.init(**options)
    except SystemExit as exit_:
        signal.signal(signal.SIGTERM, callers_handler)
        if exit_.code != signal.SIGTERM:
            raise
        ray.shutdown()  # what had started of the local cluster
        callers_handler(signal.SIGTERM, None)
        raise
    signal.signal(signal.SIGTERM, callers_handler)
