"""Ape-X PE-DDPG on a Ray cluster joined by its address: here a local cluster that this script starts and stops.

    pip install 'pe-ddpg[ray]'
    python examples/apex_local_cluster.py --actors 2 --episodes 100 --out runs/apex

On a cluster of machines, start Ray there (`ray start --head --port=6379` on the head node, `ray start
--address=HEAD_IP:6379` on the others) and pass that address as --address: the script then joins it and leaves
it running. The run folder (episodes.csv, checkpoints) is written by this process, the learner.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from types import FrameType

import pe_ddpg
from pe_ddpg.distributed.local_cluster import LocalCluster

parser = argparse.ArgumentParser(description="Ape-X PE-DDPG on Pendulum-v1, on a Ray cluster joined by address")
parser.add_argument("--actors", type=int, default=2, help="rollout actors (default: %(default)s)")
parser.add_argument("--shards", type=int, default=1, help="replay shards the buffer is split across")
parser.add_argument("--episodes", type=int, default=100, help="finished episodes over all actors")
parser.add_argument("--episode-steps", type=int, default=None, help="steps per episode (default: the task's 200)")
parser.add_argument("--learning-starts", type=int, default=1_000, help="random steps before the learner starts")
parser.add_argument("--nodes", type=int, default=2, help="nodes of the local cluster (each its own raylet)")
parser.add_argument("--address", default=None, help="an existing cluster's address (none: start a local one)")
parser.add_argument("--out", type=Path, default=Path("runs/apex"), help="the run folder, which must be new")
args = parser.parse_args()


def stop(signum: int, frame: FrameType | None) -> None:
    # SIGTERM (kill, a batch scheduler) ends the script as Ctrl-C does: the run writes its checkpoint and the
    # `finally` below stops the cluster. Python's default would end the process there and then, leaving Ray's.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: a second one must not cut the cleanup short
    raise KeyboardInterrupt


signal.signal(signal.SIGTERM, stop)

cluster = None
try:
    # The settings are checked before anything starts; the address is filled in once the cluster is up.
    config = pe_ddpg.preset("default", actors=args.actors, shards=args.shards, ray_address=args.address or "auto",
                            episodes=args.episodes, max_episode_steps=args.episode_steps,
                            random_steps=args.learning_starts, learning_starts=args.learning_starts)
    if args.address is None:
        # Every actor and shard takes one of the cluster's CPUs (logical ones: a node may have more than the machine).
        cpus = -(-(args.actors + args.shards) // args.nodes)
        cluster = LocalCluster(nodes=args.nodes, cpus_per_node=cpus, connect=False)
        config = config.replace(ray_address=cluster.address)
    result = pe_ddpg.train(config, out=args.out)
    metrics = result.metrics
    print(f"{len(result.episodes)} episodes on the cluster at {config.ray_address}: last return "
          f"{result.returns[-1]:.1f}; {metrics['updates']:.0f} learner updates for {metrics['inserts']:.0f} "
          f"inserted transitions ({metrics['samples_per_insert']:.1f} samples per insert)")
except pe_ddpg.ConfigError as error:  # a setting that cannot work: one line, and the cluster stopped all the same
    sys.exit(f"apex_local_cluster.py: {error}")
except KeyboardInterrupt:
    sys.exit("interrupted: the run continues from its last checkpoint (pe_ddpg.train(config, out=..., resume=True))")
finally:
    if cluster is not None:
        cluster.shutdown()  # every node's raylet, object store and workers
