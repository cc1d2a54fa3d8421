"""The training loop's speed: pe_ddpg's DDPG and PE-DDPG against Stable-Baselines3's DDPG (issue 4).

Every run is the thesis preset on Pendulum-v1 (400-300 networks, batch 64,
buffer 10000, tau 1e-4, Ornstein-Uhlenbeck noise 0.2) with one torch thread,
in a fresh child process. Steps per second are measured over the steps after
the warm-up, from the wall clock around every environment step, update
included. Runs are interleaved round by round, the order rotating, and the
table shows medians.

    python bench/training_bench.py [--quick] [--steps 5000] [--warmup 1000] [--rounds 3] [--out runs/bench]
    python bench/training_bench.py --profile     # where a PE-DDPG step spends its time (torch.profiler)
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

STEPS_PER_EPISODE = 200

# Each child prints one JSON line: {"steps": n, "seconds": t} for the steps after the warm-up.
PE_DDPG_CHILD = f"""
import json, sys, tempfile, torch
torch.set_num_threads(1)
from pe_ddpg import preset, train
algo, warmup, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
episodes = (warmup + steps) // {STEPS_PER_EPISODE}
with tempfile.TemporaryDirectory() as folder:
    result = train(preset("thesis", algo=algo, episodes=episodes, checkpoint_every=episodes), out=folder,
                   progress=False)
timed = [row for row in result.episodes if row["total_steps"] > warmup]
print(json.dumps({{"steps": sum(row["steps"] for row in timed),
                  "seconds": sum(row["wall_seconds"] for row in timed)}}))
"""

SB3_CHILD = """
import json, sys, time, numpy as np, torch, gymnasium as gym
torch.set_num_threads(1)
from stable_baselines3 import DDPG
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
warmup, steps = int(sys.argv[1]), int(sys.argv[2])

class Clock(BaseCallback):
    def _on_step(self):
        if self.num_timesteps == warmup:
            self.start = time.perf_counter()
        return True

env = gym.make("Pendulum-v1")
model = DDPG("MlpPolicy", env, learning_rate=1e-3, buffer_size=10_000, learning_starts=64, batch_size=64,
             tau=1e-4, gamma=0.99, train_freq=1, gradient_steps=1,
             action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.2 * np.ones(1)),
             policy_kwargs={"net_arch": [400, 300]}, seed=0, device="cpu")
clock = Clock()
model.learn(total_timesteps=warmup + steps, callback=clock)
print(json.dumps({"steps": steps, "seconds": time.perf_counter() - clock.start}))
"""

CONTENDERS = {
    "pe_ddpg DDPG": lambda warmup, steps: [sys.executable, "-c", PE_DDPG_CHILD, "ddpg", str(warmup), str(steps)],
    "pe_ddpg PE-DDPG": lambda warmup, steps: [sys.executable, "-c", PE_DDPG_CHILD, "pe-ddpg", str(warmup),
                                              str(steps)],
    "Stable-Baselines3 DDPG": lambda warmup, steps: [sys.executable, "-c", SB3_CHILD, str(warmup), str(steps)],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1000 timed steps, 2 rounds")
    parser.add_argument("--steps", type=int, default=5000, help="timed steps per run (after the warm-up)")
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--profile", action="store_true", help="profile a PE-DDPG run instead")
    options, _ = parser.parse_known_args()
    if options.profile:
        profile()
        return
    if options.quick:
        options.steps, options.warmup, options.rounds = 1000, 400, 2
    options.steps -= options.steps % STEPS_PER_EPISODE
    options.warmup -= options.warmup % STEPS_PER_EPISODE

    available = dict(CONTENDERS)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("Stable-Baselines3 is not installed: skipped (it is in bench/requirements.txt)", file=sys.stderr)
        del available["Stable-Baselines3 DDPG"]

    times: dict[str, list[float]] = {name: [] for name in available}
    names = list(available)
    for round_ in range(options.rounds):
        for name in names[round_ % len(names):] + names[:round_ % len(names)]:
            done = subprocess.run(available[name](options.warmup, options.steps), capture_output=True, text=True,
                                  check=True)
            measured = json.loads(done.stdout.strip().splitlines()[-1])
            times[name].append(measured["seconds"] / measured["steps"])
            print(f"round {round_}: {name}: {1e3 * times[name][-1]:.3f} ms/step", file=sys.stderr)

    median = {name: statistics.median(values) for name, values in times.items()}
    rows = ["| run | ms per step (median) | steps per second | runs |", "| --- | --- | --- | --- |"]
    rows += [f"| {name} | {1e3 * median[name]:.3f} | {1 / median[name]:.0f} | {len(times[name])} |"
             for name in names]
    ratios = {"PE-DDPG / DDPG time per step": median["pe_ddpg PE-DDPG"] / median["pe_ddpg DDPG"]}
    if "Stable-Baselines3 DDPG" in median:
        ratios["pe_ddpg DDPG steps/s / Stable-Baselines3 DDPG steps/s"] = (
            median["Stable-Baselines3 DDPG"] / median["pe_ddpg DDPG"])
    rows += ["", *[f"- {label}: **{value:.3f}**" for label, value in ratios.items()]]
    header = (f"Training loop, thesis preset on Pendulum-v1, 1 torch thread, {options.steps} timed steps after "
              f"{options.warmup} warm-up steps, {options.rounds} rounds; {platform.processor() or platform.machine()}, "
              f"{time.strftime('%Y-%m-%d')}")
    print(header + "\n\n" + "\n".join(rows))
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "training.json").write_text(json.dumps({"header": header, "seconds_per_step": times,
                                                   "median": median, "ratios": ratios}, indent=1))
    (out / "training.md").write_text(header + "\n\n" + "\n".join(rows) + "\n")


def profile() -> None:
    """torch.profiler over 600 PE-DDPG steps after a warm-up: the operators that take the time."""
    import torch
    from pe_ddpg import preset, train
    from torch.profiler import ProfilerActivity

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        train(preset("thesis", episodes=2), out=Path(folder) / "warm", progress=False)
        with torch.profiler.profile(activities=[ProfilerActivity.CPU]) as recorded:
            train(preset("thesis", episodes=3), out=Path(folder) / "profiled", progress=False)
    print(textwrap.dedent("""
        torch.profiler, 3 episodes (600 steps) of PE-DDPG, thesis preset, 1 thread.
        'Self CPU' is time inside the operator itself; the training loop's Python is what is not listed.
    """))
    print(recorded.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


if __name__ == "__main__":
    main()
