"""A Ray cluster of several nodes on one machine, for seeing what a run survives (the tests, bench/soak.py).

Each node is its own raylet and object store, made with Ray's own harness
(``ray.cluster_utils.Cluster``, as Ray's test suite does), listening on
127.0.0.1 only. Removing a node kills its raylet, its object store and every
worker on it, as losing a machine would. The head's failure detector is
tightened (a node is declared dead after about 10 s instead of 20) so that a
removed node's actors are restarted elsewhere soon.

    with LocalCluster(nodes=3, cpus_per_node=2) as cluster:
        pe_ddpg.train(pe_ddpg.preset("default", actors=4, shards=2, ray_address=cluster.address))
        cluster.remove_node(cluster.workers[0])
        cluster.add_node()

The head node is the one a driver on the same machine connects through; it is
never removed (losing it is losing the cluster: docs/guide/distributed.md).
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import TracebackType
from typing import Any

from . import import_ray, init_ray

__all__ = ["LocalCluster"]

# What the head's GCS waits before it declares a node dead: 10 missed checks, 1 s apart (Ray's default: 5, 3 s
# apart after a 5 s delay). Fewer, closer checks declared living nodes dead under CI's load (docs/guide/distributed.md).
_HEALTH_CHECKS = {"health_check_initial_delay_ms": 0, "health_check_period_ms": 1000,
                  "health_check_failure_threshold": 10}


class LocalCluster:
    """``nodes`` Ray nodes on the local machine (a head and ``nodes - 1`` workers), ``cpus_per_node`` CPUs each."""

    def __init__(self, nodes: int = 3, cpus_per_node: int = 2, *, object_store_mib: int = 100,
                 connect: bool = True) -> None:
        if nodes < 1 or cpus_per_node < 1 or object_store_mib < 80:
            raise ValueError(f"a local cluster needs nodes >= 1, cpus_per_node >= 1 and object_store_mib >= 80, got "
                             f"{nodes}, {cpus_per_node}, {object_store_mib}")
        self.ray = import_ray("a local cluster")
        from ray.cluster_utils import Cluster

        self.cpus_per_node = cpus_per_node
        self._node_options: dict[str, Any] = {"num_cpus": cpus_per_node,
                                              "object_store_memory": object_store_mib * 2 ** 20}
        with _callers_sigterm_kept():
            self._cluster = Cluster(initialize_head=True, head_node_args={
                **self._node_options, "include_dashboard": False, "_system_config": _HEALTH_CHECKS})
        try:
            for _ in range(nodes - 1):
                self.add_node()
            if connect:
                init_ray(self.ray, address=self.address, log_to_driver=False, logging_level=logging.WARNING,
                         configure_logging=False)
        except BaseException:
            self.shutdown()
            raise

    @property
    def address(self) -> str:
        """The GCS address (127.0.0.1:port) that ``--ray-address`` and ``ray.init`` take."""
        return str(self._cluster.address)

    @property
    def head(self) -> Any:
        """The head node (a ``ray._private.node.Node``)."""
        return self._cluster.head_node

    @property
    def workers(self) -> list[Any]:
        """The worker nodes, oldest first."""
        return list(self._cluster.worker_nodes)

    def add_node(self) -> Any:
        """Start one more worker node and wait until the cluster counts it; the node."""
        with _callers_sigterm_kept():
            node = self._cluster.add_node(wait=True, **self._node_options)
        self.wait_for_nodes(len(self._cluster.worker_nodes) + 1)
        return node

    def remove_node(self, node: Any) -> None:
        """Kill worker ``node``'s raylet, object store and workers at once (no graceful shutdown: a lost machine)."""
        if node is self._cluster.head_node:
            raise ValueError("the head node cannot be removed: the cluster ends with it")
        self._cluster.remove_node(node, allow_graceful=False)

    def wait_for_nodes(self, count: int, timeout: float = 60.0) -> None:
        """Wait until ``count`` nodes are alive in the cluster's view (only when connected)."""
        if not self.ray.is_initialized():
            return
        deadline = time.monotonic() + timeout
        while sum(node["Alive"] for node in self.ray.nodes()) != count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the cluster did not count {count} living nodes within {timeout:g} s")
            time.sleep(0.1)

    def shutdown(self) -> None:
        """Disconnect (if connected) and end every node."""
        if self.ray.is_initialized():
            self.ray.shutdown()
        self._cluster.shutdown()  # type: ignore[no-untyped-call]

    def __enter__(self) -> LocalCluster:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.shutdown()


@contextmanager
def _callers_sigterm_kept() -> Iterator[None]:
    """The caller's SIGTERM handler, put back after the block. Each node started in this process sets a handler of
    Ray's, which stops the nodes and exits at once: a run on the cluster would end without its checkpoint."""
    callers_handler = signal.getsignal(signal.SIGTERM)
    try:
        yield
    finally:
        if callers_handler is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, callers_handler)
