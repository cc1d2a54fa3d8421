"""The training loop's speed: pe_ddpg's DDPG and PE-DDPG against Stable-Baselines3's DDPG (issues 4 and 37).

Every contender is the thesis preset on Pendulum-v1 (400-300 networks, batch 64, buffer 10000, tau 1e-4,
Ornstein-Uhlenbeck noise 0.2) with one torch thread.

The paired measurement, first: all contenders live in one process and take their steps in turn, one step
each per round, in orders that give each the same places and the same predecessors (:func:`round_orders`;
for two contenders ABBA), so that whatever the machine does meanwhile falls on all of them alike. Each step
is timed by component (act, noise, env, buffer, update, and inside pe_ddpg's update the batch's tensors, the
forward passes, the backward passes, the optimizers and the target update). Two DDPG agents are paired as a
control: their ratio, which should be 1, is the benchmark's own noise.
The floor is the update's matrix products alone, in the same shapes and layouts, with the optimizers' kernel
and the target update over the same parameters: what a step cannot go below on this machine.

The separate-process measurement, second (``--rounds``, 0 skips it): each contender a fresh child process
training end to end, rounds interleaved with the order rotating; its spread across rounds is reported.

    python bench/training_bench.py [--pairs 1200] [--pair-warmup 300] [--rounds 3] [--steps 5000] [--out runs/bench]
    python bench/training_bench.py --quick     # 300 pairs, 1 separate round of 1000 steps
    python bench/training_bench.py --profile   # where a PE-DDPG step spends its time (torch.profiler)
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
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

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


BATCH = 64
BLOCK = 100  # rounds per block (fewer in a shorter run): the ratios' spread is that of the blocks' ratios


class Clock:
    """Seconds per component, for the contender whose step is running (the wrappers below add to its counts)."""

    def __init__(self) -> None:
        self.totals: dict[str, defaultdict[str, float]] = {}
        self.active: defaultdict[str, float] = defaultdict(float)

    def timed(self, component: str, function: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            begun = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.active[component] += time.perf_counter() - begun
        return wrapper


CLOCK = Clock()


class PeDdpg:
    """pe_ddpg's loop, one environment step at a time: what pe_ddpg.loop runs for the thesis preset (one-step
    returns, an update every step), each part on the clock."""

    def __init__(self, algo: str, seed: int, hidden_sizes: tuple[int, int] = (400, 300)) -> None:
        import torch
        from pe_ddpg import Agent, preset
        from pe_ddpg.buffers import make_buffer
        from pe_ddpg.envs import episode_step_limit, flat_sizes, make_env
        from pe_ddpg.noise import ExplorationNoise
        from pe_ddpg.stats import BetaSchedule

        config = preset("thesis", algo=algo, seed=seed, hidden_sizes=hidden_sizes)
        self.config, self.env = config, make_env(config)
        obs_dim, self.act_dim = flat_sizes(self.env)
        torch.manual_seed(seed)
        self.agent = Agent.from_config(config, obs_dim, self.act_dim)
        self.buffer = make_buffer(config, obs_dim, self.act_dim, seed=seed)
        self.noise = ExplorationNoise(config.noise, (self.act_dim,), config.noise_sigma, config.noise_theta, seed)
        self.beta_at = BetaSchedule.of_run(config, episode_step_limit(self.env, config))
        self.obs, _ = self.env.reset(seed=seed)
        self.total_steps = 0
        # The update's parts: the instance's own methods, so that only this agent's calls are counted.
        agent = self.agent
        agent._critic_loss = CLOCK.timed("update: target and critic forward", agent._critic_loss)  # type: ignore[method-assign]
        agent._critic_step = CLOCK.timed("update: optimizers", agent._critic_step)  # type: ignore[assignment]
        agent._actor_step = CLOCK.timed("update: optimizers", agent._actor_step)  # type: ignore[assignment]

    def step(self) -> None:
        clock = CLOCK.active
        begun = time.perf_counter()
        action = self.agent.act(self.obs)
        acted = time.perf_counter()
        action = np.clip(action + self.noise.sample(), -1.0, 1.0).astype(np.float32)
        noised = time.perf_counter()
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        stepped = time.perf_counter()
        self.buffer.add(self.obs, action, float(reward), next_obs, bool(terminated))
        self.total_steps += 1
        stored = time.perf_counter()
        clock["act"] += acted - begun
        clock["noise"] += noised - acted
        clock["env"] += stepped - noised
        clock["buffer"] += stored - stepped
        if self.total_steps >= self.config.learning_starts:
            beta = self.beta_at(self.total_steps)
            batch = self.buffer.sample(BATCH, beta=beta)
            sampled = time.perf_counter()
            update = self.agent.update(batch)
            updated = time.perf_counter()
            self.buffer.update_priorities(batch.indices, update.td_errors, generations=batch.generations)
            clock["buffer"] += sampled - stored + time.perf_counter() - updated
            clock["update"] += updated - sampled
        self.obs = next_obs
        if terminated or truncated:
            self.obs, _ = self.env.reset()
            self.noise.reset()
        clock["step"] += time.perf_counter() - begun


class Sb3Ddpg:
    """Stable-Baselines3's DDPG with the thesis preset's sizes, one environment step and one gradient step at a
    time: what its learn() does with train_freq 1, each part on the clock."""

    def __init__(self, seed: int) -> None:
        import gymnasium as gym
        import stable_baselines3.td3.td3 as td3
        from stable_baselines3 import DDPG
        from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

        self.model = model = DDPG(
            "MlpPolicy", gym.make("Pendulum-v1"), learning_rate=1e-3, buffer_size=10_000, learning_starts=64,
            batch_size=BATCH, tau=1e-4, gamma=0.99, train_freq=1, gradient_steps=1,
            action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.2 * np.ones(1)),
            policy_kwargs={"net_arch": [400, 300]}, seed=seed, device="cpu")
        _, self.callback = model._setup_learn(10**9, callback=None)
        self.callback.on_training_start(locals(), globals())
        assert model.env is not None
        model._sample_action = CLOCK.timed("act", model._sample_action)  # type: ignore[method-assign]
        model.env.step = CLOCK.timed("env", model.env.step)  # type: ignore[method-assign]
        model._store_transition = CLOCK.timed("buffer", model._store_transition)  # type: ignore[method-assign]
        model.replay_buffer.sample = CLOCK.timed("buffer", model.replay_buffer.sample)  # type: ignore[union-attr,method-assign]
        for optimizer in (model.actor.optimizer, model.critic.optimizer):
            optimizer.step = CLOCK.timed("update: optimizers", optimizer.step)  # type: ignore[method-assign]
        td3.polyak_update = CLOCK.timed("update: target update", td3.polyak_update)  # type: ignore[attr-defined]

    def step(self) -> None:
        model, clock = self.model, CLOCK.active
        assert model.env is not None and model.replay_buffer is not None
        begun = time.perf_counter()
        model.collect_rollouts(model.env, callback=self.callback, train_freq=model.train_freq,  # type: ignore[arg-type]
                               replay_buffer=model.replay_buffer, action_noise=model.action_noise,
                               learning_starts=model.learning_starts, log_interval=None)
        collected = time.perf_counter()
        if model.num_timesteps > model.learning_starts:
            sampling = clock["buffer"]
            model.train(batch_size=BATCH, gradient_steps=1)
            clock["update"] += time.perf_counter() - collected - (clock["buffer"] - sampling)
        clock["step"] += time.perf_counter() - begun


class Floor:
    """The update's arithmetic with nothing around it: its 27 matrix products (forward passes of the target actor,
    target critic, critic, actor and critic again; the critic's backward pass, the actor loss's through the critic
    to the action, the actor's), in the layouts torch's linear layers use, then the fused Adam kernel over both
    networks and the target update, over tensors of the thesis networks' shapes."""

    def __init__(self, obs_dim: int = 3, act_dim: int = 1, hidden: tuple[int, int] = (400, 300)) -> None:
        import torch

        generator = torch.Generator().manual_seed(0)

        def tensor(*shape: int) -> torch.Tensor:
            return torch.randn(*shape, generator=generator) * 0.1

        h1, h2 = hidden
        actor = [(tensor(h1, obs_dim), tensor(h1)), (tensor(h2, h1), tensor(h2)),
                 (tensor(act_dim, h2), tensor(act_dim))]
        critic = [(tensor(h1, obs_dim), tensor(h1)), (tensor(h2, h1 + act_dim), tensor(h2)), (tensor(1, h2), tensor(1))]
        self.parameters = [[t for layer in actor for t in layer], [t for layer in critic for t in layer]]
        products: list[tuple[torch.Tensor, ...]] = []

        def forward(layers: list[tuple[torch.Tensor, torch.Tensor]], inputs: list[int]) -> None:
            for (weight, bias), width in zip(layers, inputs, strict=True):
                products.append((bias, tensor(BATCH, width), weight.t(), torch.empty(BATCH, weight.shape[0])))

        def backward(layers: list[tuple[torch.Tensor, torch.Tensor]], inputs: list[int], weights: bool,
                     first_input: bool) -> None:
            for index, ((weight, _), width) in enumerate(zip(layers, inputs, strict=True)):
                gradient = tensor(BATCH, weight.shape[0])
                if weights:  # dW = g^T x
                    products.append((gradient.t(), tensor(BATCH, width), torch.empty_like(weight)))
                if index > 0 or first_input:  # dx = g W
                    products.append((gradient, weight, torch.empty(BATCH, width)))

        actor_inputs, critic_inputs = [obs_dim, h1, h2], [obs_dim, h1 + act_dim, h2]
        for layers, inputs in ((actor, actor_inputs), (critic, critic_inputs), (critic, critic_inputs),
                               (actor, actor_inputs), (critic, critic_inputs)):
            forward(layers, inputs)
        backward(critic, critic_inputs, weights=True, first_input=False)
        backward(critic[1:], critic_inputs[1:], weights=False, first_input=True)  # to the action only
        backward(actor, actor_inputs, weights=True, first_input=False)
        self.products = products
        self.gradients = [[torch.randn_like(t) * 1e-3 for t in group] for group in self.parameters]
        self.moments = [([torch.zeros_like(t) for t in group], [torch.zeros_like(t) for t in group],
                         [torch.zeros((), dtype=torch.float32) for _ in group]) for group in self.parameters]
        self.online = [t for group in self.parameters for t in group]
        self.targets = [t.clone() for t in self.online]
        self.lerp = torch._foreach_lerp_  # torch's own, not the clock's wrapper around it

    def step(self) -> None:
        import torch

        begun = time.perf_counter()
        for operands in self.products:
            if len(operands) == 4:
                torch.addmm(operands[0], operands[1], operands[2], out=operands[3])
            else:
                torch.mm(operands[0], operands[1], out=operands[2])
        multiplied = time.perf_counter()
        for group, gradients, (exp_avgs, exp_avg_sqs, steps) in zip(self.parameters, self.gradients, self.moments,
                                                                       strict=True):
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(group, gradients, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=1e-4,
                               beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8, maximize=False, grad_scale=None,
                               found_inf=None)
        stepped = time.perf_counter()
        self.lerp(self.targets, self.online, 1e-4)
        ended = time.perf_counter()
        clock = CLOCK.active
        clock["update: matrix products"] += multiplied - begun
        clock["update: optimizers"] += stepped - multiplied
        clock["update: target update"] += ended - stepped
        clock["update"] += ended - begun
        clock["step"] += ended - begun


@contextmanager
def pe_ddpg_update_parts() -> Iterator[None]:
    """pe_ddpg's update split further while the block runs: the batch's tensors, the backward passes
    (torch.autograd.grad, which only pe_ddpg's update calls here) and the target update (_foreach_lerp_)."""
    import pe_ddpg.agent
    import torch

    saved = pe_ddpg.agent._tensors, torch.autograd.grad, torch._foreach_lerp_
    pe_ddpg.agent._tensors = CLOCK.timed("update: batch to tensors", saved[0])
    torch.autograd.grad = CLOCK.timed("update: backward", saved[1])
    torch._foreach_lerp_ = CLOCK.timed("update: target update", saved[2])
    try:
        yield
    finally:
        pe_ddpg.agent._tensors, torch.autograd.grad, torch._foreach_lerp_ = saved


def balanced_orders(n: int) -> list[list[int]]:
    """Orders of n contenders in which each takes every place equally often and follows each other one equally
    often (Williams's balanced Latin square; for odd n, it and its mirror): no contender gains from the cache
    another leaves, or from its own step just before, more than any other. For two it is ABBA."""
    first = [0] + [(k + 1) // 2 if k % 2 else n - k // 2 for k in range(1, n)]
    rows = [[(place + shift) % n for place in first] for shift in range(n)]
    return rows if n % 2 == 0 else rows + [row[::-1] for row in rows]


def round_orders(n: int, seed: int) -> Iterator[list[int]]:
    """The order of every round: the rows of :func:`balanced_orders`, the contenders relabelled and the rows
    shuffled afresh for each square, so that who steps first in a round, after the last of the one before, is
    as balanced as the rest (in one fixed square each contender would always follow the same one there)."""
    rng = np.random.default_rng(seed)
    square = balanced_orders(n)
    while True:
        labels = rng.permutation(n)
        for row in rng.permutation(len(square)):
            yield [int(labels[place]) for place in square[row]]


def paired(names: list[str], pairs: int, warmup: int, seed: int) -> dict[str, Any]:
    """Every contender's steps in turn, the order reversed each round; per-step seconds by component."""
    import torch

    torch.set_num_threads(1)
    makers: dict[str, Callable[[], Any]] = {
        "pe_ddpg DDPG": lambda: PeDdpg("ddpg", seed),
        "pe_ddpg DDPG (control)": lambda: PeDdpg("ddpg", seed),
        "pe_ddpg PE-DDPG": lambda: PeDdpg("pe-ddpg", seed),
        "pe_ddpg DDPG, 8-8 networks": lambda: PeDdpg("ddpg", seed, hidden_sizes=(8, 8)),
        "Stable-Baselines3 DDPG": lambda: Sb3Ddpg(seed),
        "floor": Floor,
    }
    contenders = {name: makers[name]() for name in names}
    rounds: dict[str, list[float]] = {name: [] for name in names}
    orders = round_orders(len(names), seed)
    with pe_ddpg_update_parts():
        for round_ in range(warmup + pairs):
            for name in (names[index] for index in next(orders)):
                CLOCK.active = defaultdict(float)
                contenders[name].step()
                if round_ >= warmup:
                    total = CLOCK.totals.setdefault(name, defaultdict(float))
                    for component, seconds in CLOCK.active.items():
                        total[component] += seconds
                    rounds[name].append(CLOCK.active["step"])
    for contender in contenders.values():
        env = getattr(contender, "env", None)
        if env is not None:
            env.close()
    return {"per_step": {name: {component: seconds / pairs for component, seconds in CLOCK.totals[name].items()}
                         for name in names},
            "step_seconds": rounds}


def paired_ratio(step_seconds: dict[str, list[float]], numerator: str, denominator: str) -> dict[str, float]:
    """One contender's time over another's on the same rounds: the ratio of their medians over all rounds, and
    the median and quartiles of that ratio over blocks of BLOCK rounds (medians: a step the machine delayed,
    whoever's it was, does not move them)."""
    top, bottom = np.array(step_seconds[numerator]), np.array(step_seconds[denominator])
    size = block_size(len(top))
    blocks = [np.median(top[i:i + size]) / np.median(bottom[i:i + size]) for i in range(0, len(top) - size + 1, size)]
    low, high = np.percentile(blocks, [25, 75])
    return {"ratio": float(np.median(top) / np.median(bottom)), "block_median": float(np.median(blocks)),
            "block_q1": float(low), "block_q3": float(high), "blocks": len(blocks), "block_size": size}


def block_size(rounds: int) -> int:
    """BLOCK, or a fifth of the rounds when they are fewer than five blocks."""
    return max(1, min(BLOCK, rounds // 5))


COMPONENTS = ["act", "noise", "env", "buffer", "update", "update: batch to tensors",
              "update: target and critic forward", "update: backward", "update: optimizers", "update: target update",
              "update: matrix products", "loop"]


def paired_report(measured: dict[str, Any], names: list[str]) -> tuple[list[str], dict[str, Any]]:
    per_step = measured["per_step"]
    for times in per_step.values():
        times["loop"] = max(0.0, times["step"] - sum(times.get(c, 0.0) for c in ("act", "noise", "env", "buffer",
                                                                               "update")))
    rows = ["| us per step (mean) | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for component in [*COMPONENTS, "step"]:
        if any(component in per_step[name] for name in names):
            cells = [f"{1e6 * per_step[name][component]:.0f}" if component in per_step[name] else "" for name in names]
            label = f"**{component}**" if component == "step" else component
            rows.append(f"| {label} | " + " | ".join(cells) + " |")
    pairs = [("pe_ddpg DDPG (control)", "pe_ddpg DDPG"), ("pe_ddpg PE-DDPG", "pe_ddpg DDPG"),
             ("Stable-Baselines3 DDPG", "pe_ddpg DDPG")]
    ratios = {f"{top} / {bottom}": paired_ratio(measured["step_seconds"], top, bottom)
              for top, bottom in pairs if top in names and bottom in names}
    size = block_size(len(next(iter(measured["step_seconds"].values()))))
    rows += ["", f"| paired ratio of time per step | of the medians | median of blocks of {size} | quartiles of "
             "blocks |",
             "| --- | --- | --- | --- |"]
    rows += [f"| {label} | **{r['ratio']:.4f}** | {r['block_median']:.4f} | {r['block_q1']:.4f}-{r['block_q3']:.4f} |"
             for label, r in ratios.items()]
    if "floor" in names:
        floor = per_step["floor"]["step"]
        rows += ["", f"The floor (matrix products, Adam's kernel, the target update): **{1e6 * floor:.0f} us**."]
        for name in names:
            if name.startswith("pe_ddpg") and "8-8" not in name:
                times = per_step[name]
                rows.append(f"- {name}: step / floor **{times['step'] / floor:.2f}**, update / floor "
                            f"{times['update'] / floor:.2f}, update - floor {1e6 * (times['update'] - floor):.0f} us")
    if "pe_ddpg DDPG, 8-8 networks" in names:
        rows.append(f"- the update with 8-8 networks (its kernels next to nothing: the Python, dispatch and autograd "
                    f"around them): {1e6 * per_step['pe_ddpg DDPG, 8-8 networks']['update']:.0f} us")
    return rows, ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="300 pairs; 1 separate round of 1000 steps")
    parser.add_argument("--pairs", type=int, default=1200, help="paired rounds timed (after --pair-warmup)")
    parser.add_argument("--pair-warmup", type=int, default=300, help="paired rounds before the timed ones")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=5000, help="separate runs: timed steps (after the warm-up)")
    parser.add_argument("--warmup", type=int, default=1000, help="separate runs: steps before the timed ones")
    parser.add_argument("--rounds", type=int, default=3, help="separate runs: rounds (0: none)")
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--profile", action="store_true", help="profile a PE-DDPG run instead")
    options, _ = parser.parse_known_args()
    if options.profile:
        profile()
        return
    if options.quick:
        options.pairs, options.pair_warmup, options.steps, options.warmup, options.rounds = 300, 100, 1000, 400, 1
    options.steps -= options.steps % STEPS_PER_EPISODE
    options.warmup -= options.warmup % STEPS_PER_EPISODE

    available = dict(CONTENDERS)
    names = ["pe_ddpg DDPG", "pe_ddpg DDPG (control)", "pe_ddpg PE-DDPG", "Stable-Baselines3 DDPG",
             "pe_ddpg DDPG, 8-8 networks", "floor"]
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("Stable-Baselines3 is not installed: skipped (it is in bench/requirements.txt)", file=sys.stderr)
        del available["Stable-Baselines3 DDPG"]
        names.remove("Stable-Baselines3 DDPG")

    measured = paired(names, options.pairs, options.pair_warmup, options.seed)
    paired_rows, paired_ratios = paired_report(measured, names)
    report = {"paired": {"pairs": options.pairs, "warmup": options.pair_warmup, "per_step": measured["per_step"],
                         "ratios": paired_ratios, "step_seconds": measured["step_seconds"]}}
    machine = f"{platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d')}"
    text = [f"Paired in one process: thesis preset on Pendulum-v1, 1 torch thread, seed {options.seed}, "
            f"{options.pairs} rounds after {options.pair_warmup}, each contender one step per round, in "
            f"balanced orders; {machine}", "", *paired_rows]

    if options.rounds > 0:
        separate_rows, separate = separate_processes(available, options)
        report["separate"] = separate
        text += ["", f"Separate processes, end to end: {options.steps} timed steps after {options.warmup} warm-up "
                 f"steps, {options.rounds} rounds, each run a fresh child process", "", *separate_rows]
    print("\n".join(text))
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "training.json").write_text(json.dumps(report, indent=1))
    (out / "training.md").write_text("\n".join(text) + "\n")


def separate_processes(available: dict[str, Callable[[int, int], list[str]]],
                       options: argparse.Namespace) -> tuple[list[str], dict[str, Any]]:
    """Each contender trained in its own child, round after round, the order rotating; medians and spread."""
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
    rows = ["| run | ms per step (median) | lowest-highest | steps per second | runs |",
            "| --- | --- | --- | --- | --- |"]
    rows += [f"| {name} | {1e3 * median[name]:.3f} | {1e3 * min(times[name]):.3f}-{1e3 * max(times[name]):.3f} | "
             f"{1 / median[name]:.0f} | {len(times[name])} |" for name in names]
    round_ratios = [pe / ddpg for pe, ddpg in zip(times["pe_ddpg PE-DDPG"], times["pe_ddpg DDPG"], strict=True)]
    ratios = {"PE-DDPG / DDPG time per step": median["pe_ddpg PE-DDPG"] / median["pe_ddpg DDPG"]}
    if "Stable-Baselines3 DDPG" in median:
        ratios["pe_ddpg DDPG steps/s / Stable-Baselines3 DDPG steps/s"] = (
            median["Stable-Baselines3 DDPG"] / median["pe_ddpg DDPG"])
    rows += ["", *[f"- {label}: **{value:.3f}**" for label, value in ratios.items()],
             "- PE-DDPG / DDPG round by round: " + ", ".join(f"{ratio:.3f}" for ratio in round_ratios)]
    return rows, {"seconds_per_step": times, "median": median, "ratios": ratios, "round_ratios": round_ratios}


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
