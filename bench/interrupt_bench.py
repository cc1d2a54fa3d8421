"""How long an interrupted run takes to end, and what its checkpoint holds, in each mode.

Each round starts ``pe-ddpg train`` as a batch job would, waits until the run has recorded ``--after`` episodes
(and a little more, so that the signal comes in the middle of an episode), sends SIGTERM, and times the exit. The
report gives, per mode, the seconds from the signal to the exit (median and range over the rounds), the exit
status, the episodes recorded when the signal came and at the exit, and the checkpoint's episodes, steps and
replay size. The ``checkpoint`` mode times, in this process, the other half of the bound: one checkpoint of a full
MuJoCo-sized run (HalfCheetah-v5's 17 observations and 6 actions, a million transitions, PE-TD3's networks).
docs/results/interrupts.md has a run.

    python bench/interrupt_bench.py --modes single,realtime,mujoco,distributed,checkpoint --rounds 3
"""

from __future__ import annotations

import argparse
import csv
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import describe
from pe_ddpg import preset
from pe_ddpg.agent import Agent
from pe_ddpg.buffers import make_buffer
from pe_ddpg.checkpoint import latest_checkpoint, read_checkpoint, write_checkpoint

MODES = {
    # Pendulum-v1's 200-step episodes, the thesis's networks and learner.
    "single": (["--preset", "thesis"], 3),
    "realtime": (["--preset", "thesis", "--realtime", "0.01"], 3),
    "distributed": (["--preset", "thesis", "--actors", "2", "--shards", "2"], 6),
    # HalfCheetah-v5's 1000-step episodes with TD3's networks; learning starts after 10 episodes.
    "mujoco": (["--preset", "mujoco", "--algo", "pe-td3", "--env", "HalfCheetah-v5"], 12),
}


def rows(run: Path) -> int:
    try:
        with (run / "episodes.csv").open() as handle:
            return sum(1 for _ in csv.DictReader(handle))
    except FileNotFoundError:
        return 0


def one_round(options: list[str], after: int, folder: Path) -> dict[str, object]:
    run = folder / "run"
    command = [sys.executable, "-m", "pe_ddpg", "train", "--episodes", "100000", "--out", str(run),
               "--set", "checkpoint_every=100000", "--quiet", *options]
    child = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        while rows(run) < after:
            if child.poll() is not None:
                raise RuntimeError(f"the run ended: {child.communicate()[1]}")
            time.sleep(0.05)
        time.sleep(0.2)  # into the next episode
        recorded = rows(run)
        sent = time.monotonic()
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=120)
        seconds = time.monotonic() - sent
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    path = latest_checkpoint(run / "checkpoints")
    saved = read_checkpoint(path) if path is not None else None
    return {"seconds": seconds, "code": child.returncode, "recorded": recorded, "rows": rows(run),
            "episodes": saved.episodes_done if saved else None, "steps": saved.total_steps if saved else None,
            "replay": sum(len(buffer) for buffer in saved.buffers) if saved else None,
            "err": err.strip().splitlines()}


def checkpoint_seconds(rounds: int) -> None:
    config = preset("mujoco", algo="pe-td3", env_id="HalfCheetah-v5")
    agent = Agent.from_config(config, 17, 6)
    buffer = make_buffer(config, 17, 6, seed=0)
    rng = np.random.default_rng(0)
    part = 100_000
    for _ in range(config.buffer_size // part):
        buffer.extend(rng.standard_normal((part, 17), np.float32), rng.uniform(-1, 1, (part, 6)).astype(np.float32),
                      rng.standard_normal(part).astype(np.float32), rng.standard_normal((part, 17), np.float32),
                      np.zeros(part, np.float32), np.ones(part, np.int64))
    seconds = []
    with tempfile.TemporaryDirectory() as folder:
        for episode in range(1, rounds + 1):
            started = time.perf_counter()
            path = write_checkpoint(Path(folder), config=config, episodes_done=episode, total_steps=len(buffer),
                                    agent_state=agent.state_dict(), buffer=buffer, rng_states={}, keep=2)
            seconds.append(time.perf_counter() - started)
        size = sum(file.stat().st_size for file in path.iterdir())
    print(f"checkpoint of {len(buffer)} transitions ({size / 1e6:.0f} MB): median {statistics.median(seconds):.2f} s "
          f"(range {min(seconds):.2f}-{max(seconds):.2f}) over {rounds} writes")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    print(describe())
    for mode in args.modes.split(","):
        if mode == "checkpoint":
            checkpoint_seconds(args.rounds)
            continue
        options, after = MODES[mode]
        results = []
        for _ in range(args.rounds):
            with tempfile.TemporaryDirectory() as folder:
                results.append(one_round(options, after, Path(folder)))
        seconds = [float(result["seconds"]) for result in results]  # type: ignore[arg-type]
        print(f"{mode}: signal to exit median {statistics.median(seconds):.2f} s "
              f"(range {min(seconds):.2f}-{max(seconds):.2f}) over {len(results)} rounds")
        for result in results:
            print(f"  {result['seconds']:.2f} s, exit {result['code']}, episodes recorded {result['recorded']} at "
                  f"the signal, {result['rows']} at the exit; checkpoint: {result['episodes']} episodes, "
                  f"{result['steps']} steps, {result['replay']} transitions; stderr: {result['err']}")


if __name__ == "__main__":
    main()
